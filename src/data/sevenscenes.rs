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
use crate::Pose;

/// Which split file to read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Test,
}

impl Split {
    pub fn file_name(self) -> &'static str {
        match self {
            Split::Train => "TrainSplit.txt",
            Split::Test => "TestSplit.txt",
        }
    }
}

/// One frame: where its image is and its ground-truth camera-to-world pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub image: PathBuf,
    pub pose: Pose,
    /// The scene folder's name (`chess`, `synth`, …).
    pub scene: String,
    /// Sequence number (`seq-03` → 3).
    pub seq: u32,
    /// Frame number (`frame-000042` → 42).
    pub frame: u32,
}

/// True if `dir` looks like one scene (holds a split file).
pub(crate) fn is_scene_dir(dir: &Path) -> bool {
    dir.join(Split::Train.file_name()).is_file() || dir.join(Split::Test.file_name()).is_file()
}

/// The scenes under `root`, sorted by name: `root` itself if it is a scene folder, else every
/// subfolder that is one.
pub fn find_scenes(root: &Path) -> Result<Vec<(String, PathBuf)>, DataError> {
    if !root.is_dir() {
        let msg = if root.exists() {
            "is not a folder"
        } else {
            "no such folder"
        };
        return Err(DataError::new(root, format!("data root {msg}")));
    }
    if is_scene_dir(root) {
        return Ok(vec![(scene_name(root), root.to_path_buf())]);
    }
    let rd = std::fs::read_dir(root).map_err(|e| DataError::io(root, "cannot list folder", &e))?;
    let mut out = Vec::new();
    for ent in rd {
        let ent = ent.map_err(|e| DataError::io(root, "cannot list folder", &e))?;
        let p = ent.path();
        if p.is_dir() && is_scene_dir(&p) {
            out.push((ent.file_name().to_string_lossy().into_owned(), p));
        }
    }
    if out.is_empty() {
        return Err(DataError::new(
            root,
            "no 7-Scenes scene here: neither this folder nor any subfolder holds TrainSplit.txt or TestSplit.txt",
        ));
    }
    out.sort();
    Ok(out)
}

fn scene_name(dir: &Path) -> String {
    // `canonicalize` so that `.` still yields the folder's real name.
    let dir = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    dir.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".to_string())
}

/// Loads every frame of `split` for the chosen scenes. `root` is a scene folder or a folder of
/// scenes; an empty `scenes` means all scenes found. The result is sorted by scene, sequence,
/// frame, and every pose has been validated (see [`super::pose_txt`]).
pub fn load_split(root: &Path, scenes: &[String], split: Split) -> Result<Vec<Sample>, DataError> {
    let found = find_scenes(root)?;
    let chosen: Vec<(String, PathBuf)> = if scenes.is_empty() {
        found
    } else {
        let mut chosen = Vec::new();
        for want in scenes {
            match found.iter().find(|(name, _)| name == want) {
                Some(s) => chosen.push(s.clone()),
                None => {
                    let have: Vec<&str> = found.iter().map(|(n, _)| n.as_str()).collect();
                    return Err(DataError::new(
                        &root.join(want),
                        format!(
                            "scene '{want}' not found (scenes here: {})",
                            have.join(", ")
                        ),
                    ));
                }
            }
        }
        chosen.sort();
        chosen.dedup();
        chosen
    };

    let mut samples = Vec::new();
    for (name, dir) in &chosen {
        samples.extend(load_scene_split(dir, name, split)?);
    }
    Ok(samples)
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
