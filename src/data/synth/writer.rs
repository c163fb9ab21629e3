//! Writing a rendered scene to disk in one of the layouts the readers take: frames, poses and
//! the split (or model) files. The 7-Scenes layout is the default; `layouts` writes the others.

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma};
use rayon::prelude::*;

use super::config::{SynthConfig, SynthSummary};
use super::layouts::{self, FrameJob};
use super::paths::camera_path;
use super::scene::Scene;
use crate::data::error::DataError;
use crate::data::layout::DataFormat;
use crate::data::sample::Split;
use crate::Pose;

/// How a rendered scene is written: which layout, and the frames as PNG or JPEG.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SynthOutput {
    pub format: DataFormat,
    /// JPEG at this quality (1–100) instead of PNG.
    pub jpeg_quality: Option<u8>,
    /// COLMAP: `cameras.bin` / `images.bin` instead of the text files.
    pub colmap_binary: bool,
}

impl Default for SynthOutput {
    fn default() -> Self {
        SynthOutput {
            format: DataFormat::SevenScenes,
            jpeg_quality: None,
            colmap_binary: false,
        }
    }
}

/// [`render_scene_as`] in the 7-Scenes layout with PNG frames: `seq-01 … seq-NN`, the train
/// sequences first, and `TrainSplit.txt` / `TestSplit.txt`.
pub fn render_scene(out: &Path, cfg: &SynthConfig) -> Result<SynthSummary, DataError> {
    render_scene_as(out, cfg, &SynthOutput::default())
}

/// Renders the scene into `out` (created if needed) in `how`'s layout. Frame files of ours
/// already in the frame folders are removed first, so a re-render with fewer frames leaves no
/// stale frames.
pub fn render_scene_as(
    out: &Path,
    cfg: &SynthConfig,
    how: &SynthOutput,
) -> Result<SynthSummary, DataError> {
    cfg.validate()
        .map_err(|m| DataError::new(out, format!("invalid synthetic scene config: {m}")))?;
    if how.jpeg_quality.is_some_and(|q| !(1..=100).contains(&q)) {
        return Err(DataError::new(out, "JPEG quality must be in 1..=100"));
    }
    std::fs::create_dir_all(out).map_err(|e| DataError::io(out, "cannot create folder", &e))?;
    let scene = Scene::new(cfg);
    let n_seq = cfg.train_sequences + cfg.test_sequences;
    let ext = if how.jpeg_quality.is_some() {
        "jpg"
    } else {
        "png"
    };

    let mut jobs: Vec<FrameJob> = Vec::new();
    let mut sequences = Vec::new();
    for s in 0..n_seq {
        let seq = s as u32 + 1;
        let dir = layouts::frame_dir(how.format, seq);
        prepare_frame_dir(&out.join(&dir))?;
        let split = if s < cfg.train_sequences {
            Split::Train
        } else {
            Split::Test
        };
        let path = camera_path(cfg, seq);
        sequences.push((seq, split, path.len()));
        for (index, pose) in path.into_iter().enumerate() {
            let label = crate::data::pose_txt::parse_pose_text(&pose_text(&pose))
                .expect("a rendered pose reads back");
            let image = dir.join(layouts::frame_file(how.format, index, ext));
            jobs.push(FrameJob {
                seq,
                split,
                index,
                pose,
                label,
                image,
            });
        }
    }

    jobs.par_iter()
        .try_for_each(|job| write_frame(out, cfg, how, &scene, job))?;
    match how.format {
        DataFormat::SevenScenes => write_split_files(out, &sequences)?,
        DataFormat::Cambridge => layouts::write_cambridge(out, &jobs)?,
        DataFormat::Colmap => layouts::write_colmap(out, cfg, &jobs, how.colmap_binary)?,
    }
    let count = |sp| sequences.iter().filter(|s| s.1 == sp).map(|s| s.2).sum();
    Ok(SynthSummary {
        train_frames: count(Split::Train),
        test_frames: count(Split::Test),
        sequences,
    })
}

/// Renders and writes one frame (and, in the 7-Scenes layout, its pose and depth files).
fn write_frame(
    out: &Path,
    cfg: &SynthConfig,
    how: &SynthOutput,
    scene: &Scene,
    job: &FrameJob,
) -> Result<(), DataError> {
    let (rgb, depth) = scene.render(&job.pose, cfg.width, cfg.height, cfg.supersample);
    let color = out.join(&job.image);
    let bytes = encode(&rgb, cfg.width as u32, cfg.height as u32, how.jpeg_quality)
        .map_err(|e| DataError::new(&color, format!("cannot encode image: {e}")))?;
    std::fs::write(&color, bytes).map_err(|e| DataError::io(&color, "cannot write image", &e))?;
    if how.format != DataFormat::SevenScenes {
        return Ok(());
    }
    let stem = out
        .join(layouts::frame_dir(how.format, job.seq))
        .join(format!("frame-{:06}", job.index));
    if cfg.write_depth {
        let dpath = with_suffix(&stem, ".depth.png");
        let buf: ImageBuffer<Luma<u16>, Vec<u16>> =
            ImageBuffer::from_raw(cfg.width as u32, cfg.height as u32, depth)
                .expect("depth buffer size");
        buf.save(&dpath)
            .map_err(|e| DataError::new(&dpath, format!("cannot write depth image: {e}")))?;
    }
    let ppath = with_suffix(&stem, ".pose.txt");
    std::fs::write(&ppath, pose_text(&job.pose))
        .map_err(|e| DataError::io(&ppath, "cannot write pose file", &e))
}

/// The frame as PNG (the encoder's defaults, as `image::save_buffer` writes it) or JPEG.
fn encode(rgb: &[u8], w: u32, h: u32, jpeg: Option<u8>) -> image::ImageResult<Vec<u8>> {
    use image::ImageEncoder;
    let mut bytes = Vec::new();
    match jpeg {
        Some(q) => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, q).write_image(
            rgb,
            w,
            h,
            image::ExtendedColorType::Rgb8,
        )?,
        None => image::codecs::png::PngEncoder::new(&mut bytes).write_image(
            rgb,
            w,
            h,
            image::ExtendedColorType::Rgb8,
        )?,
    }
    Ok(bytes)
}

fn write_split_files(out: &Path, sequences: &[(u32, Split, usize)]) -> Result<(), DataError> {
    for split in [Split::Train, Split::Test] {
        let text: String = sequences
            .iter()
            .filter(|s| s.1 == split)
            .map(|s| format!("sequence{}\n", s.0))
            .collect();
        let p = out.join(split.file_name());
        std::fs::write(&p, text).map_err(|e| DataError::io(&p, "cannot write split file", &e))?;
    }
    Ok(())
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

fn prepare_frame_dir(dir: &Path) -> Result<(), DataError> {
    std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, "cannot create folder", &e))?;
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, "cannot list folder", &e))?;
    for ent in rd {
        let ent = ent.map_err(|e| DataError::io(dir, "cannot list folder", &e))?;
        let name = ent.file_name();
        let name = name.to_string_lossy();
        let ours = name.starts_with("frame")
            && [".png", ".jpg", ".pose.txt"]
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
