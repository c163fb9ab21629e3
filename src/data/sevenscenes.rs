//! The 7-Scenes folder layout:
//!
//! ```text
//! SCENE/TrainSplit.txt, SCENE/TestSplit.txt   one line per sequence: `sequence1`, `sequence2`, …
//! SCENE/seq-01/frame-000000.color.png         640×480 RGB (a `.color.jpg` is accepted too)
//! SCENE/seq-01/frame-000000.pose.txt          4×4 camera-to-world matrix, metres
//! SCENE/seq-01/frame-000000.depth.png         unused here
//! ```

use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::error::DataError;
use super::pose_txt::read_pose_file;
use super::sample::{Sample, Split};

/// True if `dir` looks like one scene (holds a split file).
pub(crate) fn is_scene_dir(dir: &Path) -> bool {
    dir.join(Split::Train.file_name()).is_file() || dir.join(Split::Test.file_name()).is_file()
}

/// Reads a split file: the sequence numbers it names, in file order.
pub fn read_split_file(path: &Path) -> Result<Vec<u32>, DataError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| DataError::io(path, "cannot read split file", &e))?;
    parse_split_text(&text, path)
}

/// [`read_split_file`] on text in memory (the fuzz target's entry point); `path` is only used
/// in error messages.
pub fn parse_split_text(text: &str, path: &Path) -> Result<Vec<u32>, DataError> {
    let mut seqs = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let num = line
            .strip_prefix("sequence")
            .or_else(|| line.strip_prefix("Sequence"))
            .and_then(|n| n.trim().parse::<u32>().ok());
        match num {
            Some(n) => {
                if !seqs.contains(&n) {
                    seqs.push(n);
                }
            }
            None => {
                return Err(DataError::at_line(
                    path,
                    i + 1,
                    format!("expected a line like 'sequence1', found '{line}'"),
                ))
            }
        }
    }
    if seqs.is_empty() {
        return Err(DataError::new(path, "split file names no sequence"));
    }
    Ok(seqs)
}

/// Loads one scene's split.
pub(crate) fn load_scene_split(
    scene_dir: &Path,
    scene: &str,
    split: Split,
) -> Result<Vec<Sample>, DataError> {
    let split_path = scene_dir.join(split.file_name());
    if !split_path.is_file() {
        return Err(DataError::new(&split_path, "split file not found"));
    }
    let mut seqs = read_split_file(&split_path)?;
    seqs.sort_unstable();

    let mut frames: Vec<(u32, u32, PathBuf, PathBuf)> = Vec::new();
    for seq in seqs {
        let seq_dir = scene_dir.join(format!("seq-{seq:02}"));
        if !seq_dir.is_dir() {
            return Err(DataError::new(
                &seq_dir,
                format!(
                    "sequence folder not found (named by {})",
                    split_path.display()
                ),
            ));
        }
        let mut this_seq = list_frames(&seq_dir)?;
        if this_seq.is_empty() {
            return Err(DataError::new(
                &seq_dir,
                "sequence folder holds no frame-NNNNNN.color.png",
            ));
        }
        this_seq.sort_by_key(|f| f.0);
        frames.extend(
            this_seq
                .into_iter()
                .map(|(f, img, pose)| (seq, f, img, pose)),
        );
    }

    // Pose files are tiny; parallel reads hide file-system latency on 40k-frame scenes.
    frames
        .par_iter()
        .map(|(seq, frame, img, pose_path)| {
            Ok(Sample {
                image: img.clone(),
                pose: read_pose_file(pose_path)?,
                scene: scene.to_string(),
                seq: *seq,
                frame: *frame,
            })
        })
        .collect()
}

/// `(frame number, colour image, pose file)` for every `frame-N.color.{png,jpg}` in `seq_dir`.
fn list_frames(seq_dir: &Path) -> Result<Vec<(u32, PathBuf, PathBuf)>, DataError> {
    let rd =
        std::fs::read_dir(seq_dir).map_err(|e| DataError::io(seq_dir, "cannot list folder", &e))?;
    let mut out: Vec<(u32, PathBuf, PathBuf)> = Vec::new();
    for ent in rd {
        let ent = ent.map_err(|e| DataError::io(seq_dir, "cannot list folder", &e))?;
        let name = ent.file_name();
        let Some(name) = name.to_str() else { continue };
        let Some(rest) = name.strip_prefix("frame-") else {
            continue;
        };
        let (digits, is_png) = if let Some(d) = rest.strip_suffix(".color.png") {
            (d, true)
        } else if let Some(d) = rest.strip_suffix(".color.jpg") {
            (d, false)
        } else {
            continue;
        };
        if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        let Ok(frame) = digits.parse::<u32>() else {
            return Err(DataError::new(
                &ent.path(),
                "frame number does not fit in 32 bits",
            ));
        };
        let pose = seq_dir.join(format!("frame-{digits}.pose.txt"));
        if !pose.is_file() {
            return Err(DataError::new(
                &pose,
                format!("pose file not found for image {name}"),
            ));
        }
        // A frame with both a PNG and a JPEG: prefer the PNG (the original 7-Scenes format).
        if let Some(prev) = out.iter_mut().find(|f| f.0 == frame) {
            if is_png {
                prev.1 = ent.path();
            }
            continue;
        }
        out.push((frame, ent.path(), pose));
    }
    Ok(out)
}
