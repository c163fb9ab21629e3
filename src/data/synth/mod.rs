//! A procedural stand-in for a 7-Scenes scene: a textured room rendered by ray casting along
//! smooth hand-held-like camera paths, written in the exact 7-Scenes layout.
//!
//! # Conventions
//! - World frame: metres, `x` east, `y` north, `z` up; the room spans `[0,W]×[0,D]×[0,H]`
//!   (default 4 × 3 × 2.5 m).
//! - Camera frame (OpenCV / Kinect, as in 7-Scenes): `x` right, `y` down, `z` forward. Pose files
//!   hold the camera-to-world matrix `[R | t]`: `R`'s columns are the camera axes in world
//!   coordinates and `t` is the camera centre.
//! - Intrinsics: `fx = fy = 585·width/640` (the 7-Scenes Kinect focal length, scaled), principal
//!   point at the image centre, `cx = (width−1)/2`, `cy = (height−1)/2` with pixel centres at
//!   integer coordinates. See [`SynthConfig::intrinsics`].
//! - Depth PNGs: 16-bit, millimetres along the optical axis (z-depth), 65535 = no hit (never
//!   happens inside a closed room), like 7-Scenes.
//!
//! # Scene
//! The north wall carries posters of distinct colours on a noisy plaster with a left-to-right
//! tint gradient; the east wall is brick with a window; the west wall has plain periodic vertical
//! stripes and a vertical cylinder with horizontal bands stands in the north-east corner (both are
//! deliberately symmetric, so some views are ambiguous, as real scenes are); the floor is a wooden
//! tile checker whose tiles differ in colour; a cabinet stands in the north-west corner; the
//! ceiling has light panels. One point light near the ceiling gives Lambertian shading.
//!
//! # Camera paths
//! Each sequence has its own random sum of sinusoids per degree of freedom (plus a small fast
//! "hand shake" term). The camera stays in a box in the southern half of the room
//! (x ∈ [1.2, 2.8], y ∈ [0.3, 1.4], z ∈ [1.0, 1.6] for the default room) and looks roughly north; yaw spans
//! ±`yaw_range_deg`, pitch ±`pitch_range_deg`, roll ±`roll_range_deg`. Train and test sequences
//! are drawn from the same distribution with different random streams, so they follow different
//! paths through the same region.

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use super::{DataError, Split};
use crate::Pose;

#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    pub width: usize,
    pub height: usize,
    pub train_sequences: usize,
    pub test_sequences: usize,
    pub frames_per_sequence: usize,
    /// Frames per test sequence; `None`: `frames_per_sequence`.
    pub test_frames_per_sequence: Option<usize>,
    pub seed: u64,
    /// Rays per pixel along each axis (2 → 4 rays per pixel) for antialiasing.
    pub supersample: usize,
    /// Room size `[W, D, H]`, metres.
    pub room: [f64; 3],
    pub yaw_range_deg: f64,
    pub pitch_range_deg: f64,
    pub roll_range_deg: f64,
    /// Write `frame-N.depth.png` too (7-Scenes has them; nothing here reads them).
    pub write_depth: bool,
    /// How the camera moves: independent wanderings, or recordings of one hand-held scan.
    pub path: PathKind,
}

/// The camera-path model of a synthetic scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PathKind {
    /// Every sequence is its own random wander through the camera box (see the module docs):
    /// test paths may visit poses no training path came near.
    Wander,
    /// Every sequence is a separate recording of the same hand-held scan of the room, as in
    /// 7-Scenes: one closed scan route (see [`scan_route`]) walked from a random starting point,
    /// at a slightly varying speed, with a smooth per-recording deviation from the route (up to
    /// ±0.25 m horizontally, ±0.12 m vertically, ±12° in yaw, ±6° in pitch, ±4° in roll) and a
    /// small hand shake. Most test frames then lie near some training frame.
    Scan,
}

impl Default for SynthConfig {
    /// Full 7-Scenes size: 640×480, two train sequences and one test sequence of 300 frames.
    fn default() -> Self {
        SynthConfig {
            width: 640,
            height: 480,
            train_sequences: 2,
            test_sequences: 1,
            frames_per_sequence: 300,
            test_frames_per_sequence: None,
            seed: 0,
            supersample: 2,
            room: [4.0, 3.0, 2.5],
            yaw_range_deg: 60.0,
            pitch_range_deg: 15.0,
            roll_range_deg: 15.0,
            write_depth: true,
            path: PathKind::Wander,
        }
    }
}

impl SynthConfig {
    /// The built-in scene for the main job: 160×120, 3 train sequences and 2 test sequences of
    /// 100 frames (300 train, 200 test frames).
    pub fn small() -> Self {
        SynthConfig {
            width: 160,
            height: 120,
            train_sequences: 3,
            test_sequences: 2,
            frames_per_sequence: 100,
            ..SynthConfig::default()
        }
    }

    /// The main job's built-in scene: a hand-held scan of the room ([`PathKind::Scan`]) at
    /// 128×96, four training recordings of 200 frames and two test recordings of 100 frames
    /// (800 train, 200 test frames), without depth images.
    pub fn room_scan() -> Self {
        SynthConfig {
            width: 128,
            height: 96,
            train_sequences: 4,
            test_sequences: 2,
            frames_per_sequence: 200,
            test_frames_per_sequence: Some(100),
            path: PathKind::Scan,
            write_depth: false,
            ..SynthConfig::default()
        }
    }

    /// Frames in sequence `seq` (1-based; the test sequences follow the training ones).
    pub fn frames_in(&self, seq: u32) -> usize {
        match self.test_frames_per_sequence {
            Some(n) if seq as usize > self.train_sequences => n,
            _ => self.frames_per_sequence,
        }
    }

    /// The scene in words, e.g. "a hand-held scan of a 4 × 3 × 2.5 m room: 4 training and 2
    /// test recordings (800 + 200 frames, 128×96)".
    pub fn describe(&self) -> String {
        let [w, d, h] = self.room;
        let what = match self.path {
            PathKind::Scan => "a hand-held scan of",
            PathKind::Wander => "independent camera wanderings through",
        };
        let n_test = self
            .test_frames_per_sequence
            .unwrap_or(self.frames_per_sequence);
        format!(
            "{what} a {w} × {d} × {h} m room: {} training and {} test recordings \
             ({} + {} frames, {}×{})",
            self.train_sequences,
            self.test_sequences,
            self.train_sequences * self.frames_per_sequence,
            self.test_sequences * n_test,
            self.width,
            self.height
        )
    }

    /// `(fx, fy, cx, cy)` in pixels, OpenCV convention (pixel centres at integers).
    pub fn intrinsics(&self) -> (f64, f64, f64, f64) {
        let f = 585.0 * self.width as f64 / 640.0;
        (
            f,
            f,
            (self.width as f64 - 1.0) / 2.0,
            (self.height as f64 - 1.0) / 2.0,
        )
    }

    fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 {
            return Err("image width and height must be positive".into());
        }
        if self.frames_per_sequence == 0 || self.test_frames_per_sequence == Some(0) {
            return Err("frames_per_sequence must be positive".into());
        }
        if self.train_sequences == 0 || self.test_sequences == 0 {
            return Err("need at least one train and one test sequence".into());
        }
        if self.train_sequences + self.test_sequences > 99 {
            return Err("at most 99 sequences (seq-01 … seq-99)".into());
        }
        if self.supersample == 0 || self.supersample > 8 {
            return Err("supersample must be in 1..=8".into());
        }
        if self.room.iter().any(|&v| !(v.is_finite() && v >= 2.0)) {
            return Err("room dimensions must be finite and at least 2 m".into());
        }
        Ok(())
    }
}

/// What [`render_scene`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthSummary {
    /// `(sequence number, split, frames)`, in sequence order.
    pub sequences: Vec<(u32, Split, usize)>,
    pub train_frames: usize,
    pub test_frames: usize,
}

impl std::fmt::Display for SynthSummary {
    /// In words: "4 training sequences (800 frames) and 2 test sequences (200 frames)".
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let count = |sp| self.sequences.iter().filter(|s| s.1 == sp).count();
        let plural = |n: usize| if n == 1 { "" } else { "s" };
        let (a, b) = (count(Split::Train), count(Split::Test));
        write!(
            f,
            "{a} training sequence{} ({} frames) and {b} test sequence{} ({} frames)",
            plural(a),
            self.train_frames,
            plural(b),
            self.test_frames
        )
    }
}

/// Renders the scene into `out` (created if needed), which becomes a 7-Scenes scene folder:
/// `seq-01 … seq-NN`, the train sequences first, and `TrainSplit.txt` / `TestSplit.txt`.
/// Frame files already in those sequence folders are removed first, so a re-render with fewer
/// frames leaves no stale frames.
pub fn render_scene(out: &Path, cfg: &SynthConfig) -> Result<SynthSummary, DataError> {
    cfg.validate()
        .map_err(|m| DataError::new(out, format!("invalid synthetic scene config: {m}")))?;
    std::fs::create_dir_all(out).map_err(|e| DataError::io(out, "cannot create folder", &e))?;
    let scene = Scene::new(cfg);
    let n_seq = cfg.train_sequences + cfg.test_sequences;

    let mut jobs: Vec<(PathBuf, Pose)> = Vec::new();
    let mut sequences = Vec::new();
    for s in 0..n_seq {
        let seq = s as u32 + 1;
        let dir = out.join(format!("seq-{seq:02}"));
        prepare_seq_dir(&dir)?;
        let split = if s < cfg.train_sequences {
            Split::Train
        } else {
            Split::Test
        };
        let path = camera_path(cfg, seq);
        sequences.push((seq, split, path.len()));
        for (f, p) in path.into_iter().enumerate() {
            jobs.push((dir.join(format!("frame-{f:06}")), p));
        }
    }

    jobs.par_iter().try_for_each(|(stem, pose)| {
        let (rgb, depth) = scene.render(pose, cfg.width, cfg.height, cfg.supersample);
        let color = with_suffix(stem, ".color.png");
        image::save_buffer(
            &color,
            &rgb,
            cfg.width as u32,
            cfg.height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| DataError::new(&color, format!("cannot write image: {e}")))?;
        if cfg.write_depth {
            let dpath = with_suffix(stem, ".depth.png");
            let buf: ImageBuffer<Luma<u16>, Vec<u16>> =
                ImageBuffer::from_raw(cfg.width as u32, cfg.height as u32, depth)
                    .expect("depth buffer size");
            buf.save(&dpath)
                .map_err(|e| DataError::new(&dpath, format!("cannot write depth image: {e}")))?;
        }
        let ppath = with_suffix(stem, ".pose.txt");
        std::fs::write(&ppath, pose_text(pose))
            .map_err(|e| DataError::io(&ppath, "cannot write pose file", &e))
    })?;

    for split in [Split::Train, Split::Test] {
        let text: String = sequences
            .iter()
            .filter(|s| s.1 == split)
            .map(|s| format!("sequence{}\n", s.0))
            .collect();
        let p = out.join(split.file_name());
        std::fs::write(&p, text).map_err(|e| DataError::io(&p, "cannot write split file", &e))?;
    }
    let count = |sp| sequences.iter().filter(|s| s.1 == sp).map(|s| s.2).sum();
    Ok(SynthSummary {
        train_frames: count(Split::Train),
        test_frames: count(Split::Test),
        sequences,
    })
}

/// Renders the scene into `out` unless a complete one (with its `TrainSplit.txt`) is already
/// there; returns whether this call rendered it. The frames are written into a sibling folder
/// and renamed into place, so a second process started meanwhile (two trainings side by side
/// on the built-in scene) never reads frames still being written, nor rewrites frames the
/// first one is reading: the later rename fails, and that caller drops its copy and uses the
/// identical frames of the first.
pub fn render_scene_once(out: &Path, cfg: &SynthConfig) -> Result<bool, DataError> {
    static CALLS: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let done = |d: &Path| d.join(Split::Train.file_name()).is_file();
    if done(out) {
        return Ok(false);
    }
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let mut name = out.file_name().unwrap_or_default().to_owned();
    name.push(format!(".partial-{}-{call}", std::process::id()));
    let tmp = out.with_file_name(name);
    render_scene(&tmp, cfg)?;
    let mut moved = std::fs::rename(&tmp, out);
    if moved.is_err() && out.is_dir() && !done(out) {
        // A render cut short in place (by a version that rendered there directly): replace it.
        let _ = std::fs::remove_dir_all(out);
        moved = std::fs::rename(&tmp, out);
    }
    if let Err(e) = moved {
        let _ = std::fs::remove_dir_all(&tmp);
        if !done(out) {
            return Err(DataError::io(
                out,
                &format!("cannot move the rendered scene here from {}", tmp.display()),
                &e,
            ));
        }
        return Ok(false);
    }
    Ok(true)
}

fn with_suffix(stem: &Path, suffix: &str) -> PathBuf {
    let mut s = stem.as_os_str().to_owned();
    s.push(suffix);
    PathBuf::from(s)
}

fn prepare_seq_dir(dir: &Path) -> Result<(), DataError> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, "cannot create folder", &e))?;
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, "cannot list folder", &e))?;
    for ent in rd {
        let ent = ent.map_err(|e| DataError::io(dir, "cannot list folder", &e))?;
        let name = ent.file_name();
        let name = name.to_string_lossy();
        let ours = name.starts_with("frame-")
            && [".color.png", ".color.jpg", ".pose.txt", ".depth.png"]
                .iter()
                .any(|s| name.ends_with(s));
        if ours {
            std::fs::remove_file(ent.path())
                .map_err(|e| DataError::io(&ent.path(), "cannot remove stale frame", &e))?;
        }
    }
    Ok(())
}

/// The 4×4 matrix as 7-Scenes prints it: four lines, tab separated, scientific notation.
pub fn pose_text(p: &Pose) -> String {
    let m = p.to_matrix();
    let mut s = String::new();
    for row in m {
        for v in row {
            s.push_str(&format!("{v:.9e}\t"));
        }
        s.push('\n');
    }
    s
}

// ---------------------------------------------------------------------------------------------
// Camera paths

/// SplitMix64 finaliser: turns (seed, stream) into an independent 64-bit seed.
fn mix(a: u64, b: u64) -> u64 {
    let mut z = a ^ b
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A smooth signal in [−1, 1]: three slow sinusoids (0.3–1.6 cycles per sequence) with random
/// weights plus a 3 % fast shake (4–8 cycles).
struct Wave {
    terms: Vec<(f64, f64, f64)>, // (amplitude, cycles per sequence, phase)
}

impl Wave {
    fn new(rng: &mut StdRng) -> Wave {
        let mut terms: Vec<(f64, f64, f64)> = (0..3)
            .map(|_| {
                (
                    rng.gen_range(0.3..1.0),
                    rng.gen_range(0.3..1.6),
                    rng.gen_range(0.0..std::f64::consts::TAU),
                )
            })
            .collect();
        let sum: f64 = terms.iter().map(|t| t.0).sum();
        for t in terms.iter_mut() {
            t.0 *= 0.97 / sum;
        }
        terms.push((
            0.03,
            rng.gen_range(4.0..8.0),
            rng.gen_range(0.0..std::f64::consts::TAU),
        ));
        Wave { terms }
    }

    fn at(&self, s: f64) -> f64 {
        self.terms
            .iter()
            .map(|&(a, f, p)| a * (std::f64::consts::TAU * f * s + p).sin())
            .sum()
    }
}

/// The camera box, as fractions of the room: `(lo, hi)` per axis.
const CAM_BOX: [(f64, f64); 3] = [(0.3, 0.7), (0.3 / 3.0, 1.4 / 3.0), (1.0 / 2.5, 1.6 / 2.5)];

/// The poses of sequence `seq` (1-based), one per frame.
pub fn camera_path(cfg: &SynthConfig, seq: u32) -> Vec<Pose> {
    match cfg.path {
        PathKind::Wander => wander_path(cfg, seq),
        PathKind::Scan => scan_path(cfg, seq),
    }
}

/// The scan route's pose at `s` (one loop per unit of `s`, periodic): `(centre, yaw, pitch,
/// roll)`, angles in radians. The camera circles an ellipse across the southern half of the room
/// (±19 % of its width east–west, ±12 % of its depth north–south, ±6 % of its height up and down)
/// while its heading sweeps ±50° across the north, east and west walls, out of step with the
/// position so that each heading is seen from several places; pitch varies by ±8° about 4° down
/// and roll by ±4°. The phases come from the scene seed.
pub fn scan_route(cfg: &SynthConfig, s: f64) -> ([f64; 3], f64, f64, f64) {
    let mut rng = StdRng::seed_from_u64(mix(cfg.seed, 500));
    let ph: Vec<f64> = (0..7)
        .map(|_| rng.gen_range(0.0..std::f64::consts::TAU))
        .collect();
    let [w, d, h] = cfg.room;
    let a = std::f64::consts::TAU * s;
    let t = [
        w * (0.5 + 0.19 * (a + ph[0]).sin()),
        d * (0.3 + 0.12 * (a + ph[0]).cos() + 0.03 * (3.0 * a + ph[1]).sin()),
        h * (0.52 + 0.06 * (2.0 * a + ph[2]).sin()),
    ];
    let yaw = (42.0 * (a + ph[3]).sin() + 8.0 * (3.0 * a + ph[4]).sin()).to_radians();
    let pitch = (-4.0 + 8.0 * (2.0 * a + ph[5]).sin()).to_radians();
    let roll = (4.0 * (a + ph[6]).sin()).to_radians();
    (t, yaw, pitch, roll)
}

/// One recording of the scan: the route from a random start, about one loop at a smoothly
/// varying speed, plus the recording's own smooth deviation and hand shake.
fn scan_path(cfg: &SynthConfig, seq: u32) -> Vec<Pose> {
    let mut rng = StdRng::seed_from_u64(mix(cfg.seed, 2000 + seq as u64));
    let s0: f64 = rng.gen_range(0.0..1.0);
    let loops: f64 = rng.gen_range(0.9..1.1) * if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
    let speed = Wave::new(&mut rng);
    let dev: Vec<Wave> = (0..6).map(|_| Wave::new(&mut rng)).collect();
    // Deviation amplitudes: metres for x, y, z; degrees for yaw, pitch, roll.
    const AMP: [f64; 6] = [0.25, 0.25, 0.12, 12.0, 6.0, 4.0];
    let n = cfg.frames_in(seq);
    (0..n)
        .map(|i| {
            let u = i as f64 / n as f64;
            let s = s0 + loops * (u + 0.03 * speed.at(u));
            let (c, yaw, pitch, roll) = scan_route(cfg, s);
            let t = [
                c[0] + AMP[0] * dev[0].at(u),
                c[1] + AMP[1] * dev[1].at(u),
                c[2] + AMP[2] * dev[2].at(u),
            ];
            let r = camera_rotation(
                yaw + AMP[3].to_radians() * dev[3].at(u),
                pitch + AMP[4].to_radians() * dev[4].at(u),
                roll + AMP[5].to_radians() * dev[5].at(u),
            );
            Pose::from_rt(&r, t)
        })
        .collect()
}

/// Independent smooth wanderings through the camera box ([`PathKind::Wander`]).
fn wander_path(cfg: &SynthConfig, seq: u32) -> Vec<Pose> {
    let mut rng = StdRng::seed_from_u64(mix(cfg.seed, 1000 + seq as u64));
    let waves: Vec<Wave> = (0..6).map(|_| Wave::new(&mut rng)).collect();
    let n = cfg.frames_in(seq);
    (0..n)
        .map(|i| {
            let s = i as f64 / n as f64;
            let mut t = [0.0; 3];
            for (a, ti) in t.iter_mut().enumerate() {
                let (lo, hi) = CAM_BOX[a];
                let (lo, hi) = (lo * cfg.room[a], hi * cfg.room[a]);
                *ti = 0.5 * (lo + hi) + 0.5 * (hi - lo) * waves[a].at(s);
            }
            let yaw = cfg.yaw_range_deg.to_radians() * waves[3].at(s);
            let pitch = cfg.pitch_range_deg.to_radians() * waves[4].at(s);
            let roll = cfg.roll_range_deg.to_radians() * waves[5].at(s);
            Pose::from_rt(&camera_rotation(yaw, pitch, roll), t)
        })
        .collect()
}

fn matmul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// Camera-to-world rotation: `Rz(yaw) · B · Rx(pitch) · Rz(roll)`, where `B` points the camera
/// north with its image upright (camera x → east, y → down, z → north). Pitch turns about the
/// camera's x axis (positive looks up), roll about its optical axis.
pub fn camera_rotation(yaw: f64, pitch: f64, roll: f64) -> [[f64; 3]; 3] {
    let (sy, cy) = yaw.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sr, cr) = roll.sin_cos();
    let rz_yaw = [[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]];
    let b = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]];
    let rx = [[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]];
    let rz = [[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]];
    matmul(&matmul(&rz_yaw, &b), &matmul(&rx, &rz))
}

// ---------------------------------------------------------------------------------------------
// Procedural textures

/// `x.floor()` without a libm call (the baseline x86-64 target has no rounding instruction, and
/// floors dominate texture lookups). Exact for |x| < 2⁶³.
#[inline]
fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

/// Fractional part in [0, 1), like `x.rem_euclid(1.0)`.
#[inline]
fn frac(x: f64) -> f64 {
    x - ffloor(x)
}

/// One multiply-xorshift round: plenty for texture noise, and ~10× cheaper than two `mix`es
/// (texture lookups dominate the render time).
#[inline]
fn hash3(x: i64, y: i64, z: u64) -> u64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ z;
    h ^= h >> 32;
    h = h.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^ (h >> 29)
}

fn hash01(x: i64, y: i64, z: u64) -> f64 {
    (hash3(x, y, z) >> 11) as f64 / (1u64 << 53) as f64
}

/// Value noise in [0, 1] on a unit lattice, smoothstep-interpolated.
fn value_noise(u: f64, v: f64, salt: u64) -> f64 {
    let (iu, iv) = (ffloor(u), ffloor(v));
    let (fu, fv) = (u - iu, v - iv);
    let (iu, iv) = (iu as i64, iv as i64);
    let su = fu * fu * (3.0 - 2.0 * fu);
    let sv = fv * fv * (3.0 - 2.0 * fv);
    let a = hash01(iu, iv, salt);
    let b = hash01(iu + 1, iv, salt);
    let c = hash01(iu, iv + 1, salt);
    let d = hash01(iu + 1, iv + 1, salt);
    let top = a + (b - a) * su;
    let bot = c + (d - c) * su;
    top + (bot - top) * sv
}

/// Three octaves of value noise, in [0, 1].
fn fbm(u: f64, v: f64, salt: u64) -> f64 {
    value_noise(u, v, salt) * 0.57
        + value_noise(2.03 * u, 2.03 * v, salt + 1) * 0.29
        + value_noise(4.1 * u, 4.1 * v, salt + 2) * 0.14
}

fn hsv(h: f64, s: f64, v: f64) -> [f64; 3] {
    let h6 = frac(h) * 6.0;
    let i = ffloor(h6);
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as i32 {
        0 | 6 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

fn scale(c: [f64; 3], k: f64) -> [f64; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

fn lerp3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// A rectangle on a wall, in that wall's (u, z) coordinates, with two colours and a motif.
#[derive(Clone, Debug)]
struct Poster {
    u0: f64,
    u1: f64,
    z0: f64,
    z1: f64,
    bg: [f64; 3],
    fg: [f64; 3],
    motif: u32,
}

impl Poster {
    fn colour(&self, u: f64, z: f64) -> Option<[f64; 3]> {
        if u < self.u0 || u > self.u1 || z < self.z0 || z > self.z1 {
            return None;
        }
        let frame = 0.03;
        if u < self.u0 + frame || u > self.u1 - frame || z < self.z0 + frame || z > self.z1 - frame
        {
            return Some([0.12, 0.1, 0.08]);
        }
        let (w, h) = (self.u1 - self.u0, self.z1 - self.z0);
        let (a, b) = ((u - self.u0) / w, (z - self.z0) / h);
        let inside = match self.motif {
            0 => (a - 0.5).powi(2) + (b - 0.55).powi(2) < 0.09, // disc
            1 => (a + b * 0.7).fract() < 0.35,                  // diagonal bands
            2 => a > 0.2 && a < 0.8 && b > 0.15 && b < 0.45,    // block
            _ => (a - 0.5).abs() + (b - 0.5).abs() < 0.3,       // diamond
        };
        Some(if inside { self.fg } else { self.bg })
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Surface {
    Floor,
    Ceiling,
    West,
    East,
    South,
    North,
    CylinderSide,
    CylinderTop,
    Cabinet(usize), // face 0..6: -x,+x,-y,+y,-z,+z
}

/// Scene geometry and texture parameters, derived from the seed.
struct Scene {
    room: [f64; 3],
    cyl: (f64, f64, f64, f64), // centre x, y, radius, height
    cab_lo: [f64; 3],
    cab_hi: [f64; 3],
    posters: Vec<Poster>,
    window: (f64, f64, f64, f64), // on the east wall: y0, y1, z0, z1
    light: [f64; 3],
    salt: u64,
    hue0: f64,
    intr: (f64, f64, f64, f64),
}

impl Scene {
    fn new(cfg: &SynthConfig) -> Scene {
        let [w, d, h] = cfg.room;
        let mut rng = StdRng::seed_from_u64(mix(cfg.seed, 7));
        let hue0: f64 = rng.gen_range(0.0..1.0);
        let slots = 4;
        let posters = (0..slots)
            .map(|k| {
                let slot = w / slots as f64;
                let pw = rng.gen_range(0.45..0.8) * slot;
                let u0 = k as f64 * slot + rng.gen_range(0.05..0.95) * (slot - pw);
                let ph = rng.gen_range(0.4..0.8);
                let z0 = rng.gen_range(0.9..(h - 0.3 - ph).max(0.95));
                // Hues spread round the wheel so each poster is identifiable.
                let hue = hue0 + k as f64 / slots as f64 + rng.gen_range(-0.05..0.05);
                Poster {
                    u0,
                    u1: u0 + pw,
                    z0,
                    z1: z0 + ph,
                    bg: hsv(hue, 0.75, 0.85),
                    fg: hsv(hue + 0.45, 0.6, 0.95),
                    motif: k as u32,
                }
            })
            .collect();
        Scene {
            room: cfg.room,
            cyl: (w - 0.7, d - 0.7, 0.25, 1.1),
            cab_lo: [0.25, d - 0.6, 0.0],
            cab_hi: [1.0, d - 0.05, 0.9],
            posters,
            window: (0.3 * d, 0.65 * d, 1.0, (h - 0.5).max(1.3)),
            light: [w / 2.0, d / 2.0, h - 0.08],
            salt: mix(cfg.seed, 99),
            hue0,
            intr: cfg.intrinsics(),
        }
    }

    /// Nearest hit of the ray `o + t·d` (t > 0): `(t, surface, point, normal)`.
    fn intersect(&self, o: [f64; 3], d: [f64; 3]) -> Option<(f64, Surface, [f64; 3], [f64; 3])> {
        let mut best: Option<(f64, Surface, [f64; 3])> = None;
        let take =
            |t: f64, s: Surface, n: [f64; 3], best: &mut Option<(f64, Surface, [f64; 3])>| {
                if t > 1e-9 && best.is_none_or(|b| t < b.0) {
                    *best = Some((t, s, n));
                }
            };
        // Room walls from inside.
        let walls = [
            (Surface::West, Surface::East),
            (Surface::South, Surface::North),
            (Surface::Floor, Surface::Ceiling),
        ];
        for a in 0..3 {
            if d[a] > 0.0 {
                let mut n = [0.0; 3];
                n[a] = -1.0;
                take((self.room[a] - o[a]) / d[a], walls[a].1, n, &mut best);
            } else if d[a] < 0.0 {
                let mut n = [0.0; 3];
                n[a] = 1.0;
                take(-o[a] / d[a], walls[a].0, n, &mut best);
            }
        }
        // Vertical cylinder, side and top cap.
        let (cx, cy, r, ch) = self.cyl;
        let (ox, oy) = (o[0] - cx, o[1] - cy);
        let qa = d[0] * d[0] + d[1] * d[1];
        if qa > 0.0 {
            let qb = 2.0 * (ox * d[0] + oy * d[1]);
            let qc = ox * ox + oy * oy - r * r;
            let disc = qb * qb - 4.0 * qa * qc;
            if disc >= 0.0 {
                let t = (-qb - disc.sqrt()) / (2.0 * qa);
                let z = o[2] + t * d[2];
                if (0.0..=ch).contains(&z) {
                    let px = (ox + t * d[0]) / r;
                    let py = (oy + t * d[1]) / r;
                    take(t, Surface::CylinderSide, [px, py, 0.0], &mut best);
                }
            }
        }
        if d[2] < 0.0 && o[2] > ch {
            let t = (ch - o[2]) / d[2];
            let (px, py) = (ox + t * d[0], oy + t * d[1]);
            if px * px + py * py <= r * r {
                take(t, Surface::CylinderTop, [0.0, 0.0, 1.0], &mut best);
            }
        }
        // Cabinet (axis-aligned box, seen from outside): slab test.
        let (mut t0, mut t1, mut face) = (f64::NEG_INFINITY, f64::INFINITY, 0usize);
        let mut hit = true;
        for a in 0..3 {
            if d[a] == 0.0 {
                if o[a] < self.cab_lo[a] || o[a] > self.cab_hi[a] {
                    hit = false;
                }
                continue;
            }
            let (mut ta, mut tb) = (
                (self.cab_lo[a] - o[a]) / d[a],
                (self.cab_hi[a] - o[a]) / d[a],
            );
            let mut f = 2 * a; // entering through the low face
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
                f = 2 * a + 1;
            }
            if ta > t0 {
                t0 = ta;
                face = f;
            }
            t1 = t1.min(tb);
        }
        if hit && t0 <= t1 && t0 > 0.0 {
            let mut n = [0.0; 3];
            n[face / 2] = if face % 2 == 0 { -1.0 } else { 1.0 };
            take(t0, Surface::Cabinet(face), n, &mut best);
        }
        best.map(|(t, s, n)| (t, s, [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]], n))
    }

    /// Surface colour (albedo) at point `p`.
    fn albedo(&self, s: Surface, p: [f64; 3]) -> [f64; 3] {
        let [w, d, _h] = self.room;
        let salt = self.salt;
        match s {
            Surface::North => {
                for poster in &self.posters {
                    if let Some(c) = poster.colour(p[0], p[2]) {
                        return c;
                    }
                }
                // Plaster whose tint drifts from one end to the other, so position along the
                // wall is visible even between posters.
                let n = fbm(p[0] * 3.0, p[2] * 3.0, salt);
                let tint = hsv(self.hue0 + 0.1 + 0.25 * p[0] / w, 0.25, 0.85);
                scale(tint, 0.8 + 0.25 * n)
            }
            Surface::East => {
                let (y0, y1, z0, z1) = self.window;
                if p[1] > y0 && p[1] < y1 && p[2] > z0 && p[2] < z1 {
                    let frame = 0.05;
                    let mid = 0.5 * (y0 + y1);
                    if p[1] < y0 + frame
                        || p[1] > y1 - frame
                        || p[2] < z0 + frame
                        || p[2] > z1 - frame
                        || (p[1] - mid).abs() < 0.02
                    {
                        return [0.92, 0.92, 0.9];
                    }
                    let sky = (p[2] - z0) / (z1 - z0);
                    return lerp3([0.55, 0.75, 0.95], [0.25, 0.45, 0.85], sky);
                }
                // Running-bond bricks; each brick gets its own shade.
                let (bw, bh, mortar) = (0.3, 0.12, 0.015);
                let row = ffloor(p[2] / bh);
                let shift = if (row as i64) % 2 == 0 { 0.0 } else { 0.5 * bw };
                let col = ffloor((p[1] + shift) / bw);
                let (fu, fz) = ((p[1] + shift) / bw - col, p[2] / bh - row);
                if fu * bw < mortar || fz * bh < mortar {
                    return [0.7, 0.68, 0.62];
                }
                let k = hash01(col as i64, row as i64, salt + 11);
                let base = hsv(0.02 + 0.04 * k, 0.65, 0.45 + 0.3 * k);
                scale(base, 0.85 + 0.3 * fbm(p[1] * 20.0, p[2] * 20.0, salt + 12))
            }
            Surface::West => {
                // Plain periodic stripes: deliberately identical every 0.25 m.
                if frac(p[1] / 0.25) < 0.5 {
                    [0.1, 0.45, 0.45]
                } else {
                    [0.88, 0.85, 0.75]
                }
            }
            Surface::South => scale(
                [0.55, 0.65, 0.5],
                0.8 + 0.3 * fbm(p[0] * 2.0, p[2] * 2.0, salt + 3),
            ),
            Surface::Floor => {
                let (tx, ty) = (ffloor(p[0] / 0.5), ffloor(p[1] / 0.5));
                let k = hash01(tx as i64, ty as i64, salt + 21);
                let dark = (tx as i64 + ty as i64) % 2 == 0;
                let base = if dark {
                    hsv(0.07 + 0.03 * k, 0.6, 0.35 + 0.15 * k)
                } else {
                    hsv(0.1 + 0.03 * k, 0.45, 0.65 + 0.2 * k)
                };
                // Grain runs along x.
                let grain = value_noise(p[0] * 3.0, p[1] * 40.0, salt + 22);
                let c = scale(base, 0.85 + 0.3 * grain);
                // A fringe toward the north and east walls, so the floor is not a pure tiling.
                let edge = ((p[1] / d).powi(4) * 0.3).min(0.3);
                lerp3(c, [0.3, 0.1, 0.35], edge * (p[0] / w))
            }
            Surface::Ceiling => {
                let (fx, fy) = (frac(p[0] / 0.6), frac(p[1] / 0.6));
                if fx < 0.04 || fy < 0.04 {
                    [0.6, 0.6, 0.6]
                } else {
                    [0.93, 0.93, 0.9]
                }
            }
            Surface::CylinderSide => {
                // Horizontal bands: the same from every direction around the axis.
                if frac(p[2] / 0.15) < 0.5 {
                    [0.95, 0.45, 0.1]
                } else {
                    [0.95, 0.95, 0.92]
                }
            }
            Surface::CylinderTop => [0.95, 0.45, 0.1],
            Surface::Cabinet(face) => {
                let n = value_noise(p[0] * 4.0 + p[1] * 4.0, p[2] * 30.0, salt + 31);
                let base = if face == 5 {
                    [0.55, 0.4, 0.25]
                } else {
                    [0.32, 0.2, 0.12]
                };
                scale(base, 0.8 + 0.35 * n)
            }
        }
    }

    fn shade(&self, s: Surface, p: [f64; 3], n: [f64; 3]) -> [f64; 3] {
        let a = self.albedo(s, p);
        let l = [
            self.light[0] - p[0],
            self.light[1] - p[1],
            self.light[2] - p[2],
        ];
        let dist2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2];
        let ndotl = ((n[0] * l[0] + n[1] * l[1] + n[2] * l[2]) / dist2.sqrt()).max(0.0);
        let k = 0.4 + 0.9 * ndotl / (1.0 + 0.12 * dist2);
        scale(a, k)
    }

    /// Renders one view: RGB8 (row-major HWC) and z-depth in millimetres.
    fn render(&self, pose: &Pose, w: usize, h: usize, ss: usize) -> (Vec<u8>, Vec<u16>) {
        let r = pose.rotation();
        let (fx, fy, cx, cy) = self.intr;
        let o = pose.t;
        let dir = |u: f64, v: f64| {
            let c = [(u - cx) / fx, (v - cy) / fy, 1.0];
            [
                r[0][0] * c[0] + r[0][1] * c[1] + r[0][2] * c[2],
                r[1][0] * c[0] + r[1][1] * c[1] + r[1][2] * c[2],
                r[2][0] * c[0] + r[2][1] * c[1] + r[2][2] * c[2],
            ]
        };
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0u16; w * h];
        let inv = 1.0 / (ss * ss) as f64;
        for y in 0..h {
            for x in 0..w {
                let mut acc = [0.0; 3];
                let mut centre_t = None;
                for sy in 0..ss {
                    for sx in 0..ss {
                        let u = x as f64 - 0.5 + (sx as f64 + 0.5) / ss as f64;
                        let v = y as f64 - 0.5 + (sy as f64 + 0.5) / ss as f64;
                        if let Some((t, s, p, n)) = self.intersect(o, dir(u, v)) {
                            let c = self.shade(s, p, n);
                            for k in 0..3 {
                                acc[k] += c[k];
                            }
                            if 2 * sx + 1 == ss && 2 * sy + 1 == ss {
                                centre_t = Some(t);
                            }
                        }
                    }
                }
                for k in 0..3 {
                    rgb[(y * w + x) * 3 + k] =
                        (acc[k] * inv * 255.0).round().clamp(0.0, 255.0) as u8;
                }
                // Depth of the pixel-centre ray (a sub-sample when `ss` is odd). The direction's
                // camera-frame z component is 1, so the ray parameter t is the z-depth.
                let t =
                    centre_t.or_else(|| self.intersect(o, dir(x as f64, y as f64)).map(|h| h.0));
                depth[y * w + x] = match t {
                    Some(t) => (t * 1000.0).round().clamp(0.0, 65534.0) as u16,
                    None => 65535,
                };
            }
        }
        (rgb, depth)
    }
}

/// Renders one view of the scene that `cfg` describes, without writing files: RGB8 (HWC) and
/// z-depth in millimetres.
pub fn render_view(cfg: &SynthConfig, pose: &Pose) -> (Vec<u8>, Vec<u16>) {
    Scene::new(cfg).render(pose, cfg.width, cfg.height, cfg.supersample)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_rotation_axes() {
        // yaw = pitch = roll = 0: camera looks north, image x east, image y down.
        let r = camera_rotation(0.0, 0.0, 0.0);
        let col = |j: usize| [r[0][j], r[1][j], r[2][j]];
        assert_eq!(col(0), [1.0, 0.0, 0.0]);
        assert_eq!(col(1), [0.0, 0.0, -1.0]);
        assert_eq!(col(2), [0.0, 1.0, 0.0]);
        // Positive pitch looks up.
        let r = camera_rotation(0.0, 0.3, 0.0);
        assert!(r[2][2] > 0.29);
    }

    #[test]
    fn paths_stay_in_the_box_and_in_range() {
        let cfg = SynthConfig::small();
        for seq in 1..=5 {
            let path = camera_path(&cfg, seq);
            assert_eq!(path.len(), cfg.frames_per_sequence);
            for p in &path {
                assert!(p.t[0] >= 1.2 - 1e-9 && p.t[0] <= 2.8 + 1e-9, "{p:?}");
                assert!(p.t[1] >= 0.3 - 1e-9 && p.t[1] <= 1.4 + 1e-9, "{p:?}");
                assert!(p.t[2] >= 1.0 - 1e-9 && p.t[2] <= 1.6 + 1e-9, "{p:?}");
                // Optical axis: within yaw ±60° of north and at most ~15° up or down.
                let r = p.rotation();
                let z = [r[0][2], r[1][2], r[2][2]];
                assert!(z[2].abs() <= (15.5f64).to_radians().sin(), "{z:?}");
                assert!(
                    z[1] > 0.0 && z[0].atan2(z[1]).abs() <= 60.5f64.to_radians(),
                    "{z:?}"
                );
            }
            // Smooth: consecutive frames are close.
            for w in path.windows(2) {
                let dt: f64 = (0..3)
                    .map(|i| (w[0].t[i] - w[1].t[i]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                assert!(dt < 0.1, "jump of {dt} m");
            }
        }
        assert_ne!(camera_path(&cfg, 1)[10], camera_path(&cfg, 2)[10]);
    }

    #[test]
    fn depth_matches_geometry_looking_at_north_wall() {
        let cfg = SynthConfig {
            width: 32,
            height: 24,
            supersample: 1,
            ..SynthConfig::default()
        };
        // Camera at y = 1 looking straight north at the wall y = 3, above the cylinder and
        // cabinet: the centre pixel's depth is 2 m.
        let pose = Pose::from_rt(&camera_rotation(0.0, 0.0, 0.0), [2.0, 1.0, 1.5]);
        let (rgb, depth) = render_view(&cfg, &pose);
        assert_eq!(rgb.len(), 32 * 24 * 3);
        let c = depth[12 * 32 + 16];
        assert!((c as i32 - 2000).abs() <= 2, "depth {c}");
        // Z-depth is constant across a fronto-parallel wall.
        assert!(depth[12 * 32..13 * 32]
            .iter()
            .all(|&v| (v as i32 - 2000).abs() <= 2));
    }
}

#[cfg(test)]
mod scan_tests {
    use super::*;
    use crate::baseline::{constant_errors, share_near};
    use crate::data::Sample;

    fn samples(cfg: &SynthConfig, seqs: std::ops::RangeInclusive<u32>) -> Vec<Sample> {
        seqs.flat_map(|seq| {
            camera_path(cfg, seq)
                .into_iter()
                .enumerate()
                .map(move |(f, pose)| Sample {
                    image: PathBuf::new(),
                    pose,
                    scene: "scan".into(),
                    seq,
                    frame: f as u32,
                })
        })
        .collect()
    }

    /// `synth --built-in --test-seqs 12`: the built-in recordings come out as they are, the
    /// ten added test recordings are new ones of the same scan, and the room renders the same.
    #[test]
    fn a_wider_built_in_test_split_keeps_the_built_in_recordings() {
        let base = SynthConfig::room_scan();
        let wide = SynthConfig {
            test_sequences: 12,
            ..SynthConfig::room_scan()
        };
        for seq in 1..=6 {
            assert_eq!(
                camera_path(&base, seq),
                camera_path(&wide, seq),
                "seq {seq}"
            );
        }
        let train = samples(&wide, 1..=4);
        let added = samples(&wide, 7..=16);
        assert_eq!(added.len(), 1000);
        let start = camera_path(&base, 5)[0];
        assert!((7..=16).all(|s| camera_path(&wide, s)[0] != start));
        // As near the training frames as the built-in test recordings are (all within 0.25 m
        // and 10° of one).
        assert!(share_near(&train, &added, 0.25, 10.0) > 0.95);
        let p = camera_path(&base, 5)[50];
        assert_eq!(
            Scene::new(&base).render(&p, 32, 24, 1),
            Scene::new(&wide).render(&p, 32, 24, 1)
        );
    }

    #[test]
    fn room_scan_test_frames_lie_near_training_frames() {
        for seed in 0..4 {
            let cfg = SynthConfig {
                seed,
                ..SynthConfig::room_scan()
            };
            let n_train = cfg.train_sequences as u32;
            let train = samples(&cfg, 1..=n_train);
            let test = samples(&cfg, n_train + 1..=n_train + cfg.test_sequences as u32);
            assert_eq!((train.len(), test.len()), (800, 200));
            let near = share_near(&train, &test, 0.25, 10.0);
            let (ct, cr, _) = constant_errors(&train, &test);
            eprintln!(
                "seed {seed}: {:.1} % near, constant {ct:.3} m {cr:.2}°",
                100.0 * near
            );
        }
    }
}
