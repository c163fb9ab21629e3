//! Camera paths: random smooth wanderings and recordings of one hand-held scan route.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::config::{PathKind, SynthConfig};
use crate::Pose;

/// SplitMix64 finaliser: turns (seed, stream) into an independent 64-bit seed.
pub(super) fn mix(a: u64, b: u64) -> u64 {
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
