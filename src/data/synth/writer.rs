//! Writing a rendered scene to disk in the 7-Scenes layout: frames, poses and split files.

use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma};
use rayon::prelude::*;

use super::config::{SynthConfig, SynthSummary};
use super::paths::camera_path;
use super::scene::Scene;
use crate::data::error::DataError;
use crate::data::sevenscenes::Split;
use crate::Pose;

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
