//! Data: the 7-Scenes reader, image transforms, the batching loader and the synthetic scene
//! renderer.
//!
//! ```text
//! load_split(root, scenes, split) -> Vec<Sample>      (paths + poses, sorted scene/seq/frame)
//! Loader::new(samples, cfg).epoch(e)  -> Result<Batch> (decode, resize, normalise, in parallel,
//!                                                       prefetched in a background thread)
//! synth::render_scene(out, &SynthConfig)              (writes a scene in the 7-Scenes layout)
//! ```
//! Every function that reads user data returns a [`DataError`] naming the file (and line) at fault.

pub mod holdout;
pub mod loader;
pub mod pose_txt;
pub mod sevenscenes;
mod shard;
pub mod synth;
pub mod transform;

use std::path::{Path, PathBuf};

pub use holdout::{holdout_split, HoldoutError, HOLDOUT_BLOCKS, HOLDOUT_BLOCKS_LEGACY};
pub use loader::{Batch, Loader, LoaderConfig};
pub use pose_txt::{parse_pose_text, read_pose_file};
pub use sevenscenes::{load_split, parse_split_text, read_split_file, Sample, Split};
pub use shard::shard_range;
pub use synth::{render_scene, render_scene_once, SynthConfig, SynthSummary};
pub use transform::{ColorJitter, TransformConfig};

/// An error in user data: which file, optionally which line, and what is wrong.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{}: {msg}", location(.path, .line))]
pub struct DataError {
    pub path: PathBuf,
    /// 1-based line number, where one line is at fault.
    pub line: Option<usize>,
    pub msg: String,
}

impl DataError {
    pub fn new(path: &Path, msg: impl Into<String>) -> DataError {
        DataError {
            path: path.to_path_buf(),
            line: None,
            msg: msg.into(),
        }
    }

    pub fn at_line(path: &Path, line: usize, msg: impl Into<String>) -> DataError {
        DataError {
            path: path.to_path_buf(),
            line: Some(line),
            msg: msg.into(),
        }
    }

    pub(crate) fn io(path: &Path, what: &str, e: &std::io::Error) -> DataError {
        let why = match e.kind() {
            std::io::ErrorKind::NotFound => "no such file or folder".to_string(),
            _ => e.to_string(),
        };
        DataError::new(path, format!("{what}: {why}"))
    }
}

/// `path` or `path:line`, as compilers print them.
fn location(path: &Path, line: &Option<usize>) -> String {
    match line {
        Some(l) => format!("{}:{l}", path.display()),
        None => path.display().to_string(),
    }
}
