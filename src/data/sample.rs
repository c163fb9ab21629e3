//! What every layout reader yields: [`Sample`]s of a [`Split`].

use std::path::PathBuf;

use crate::Pose;

/// Which part of a scene to read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Test,
}

impl Split {
    /// The 7-Scenes split file: `TrainSplit.txt` / `TestSplit.txt`.
    pub fn file_name(self) -> &'static str {
        match self {
            Split::Train => "TrainSplit.txt",
            Split::Test => "TestSplit.txt",
        }
    }

    /// `train` / `test`, as messages and the other layouts' file names use it.
    pub fn as_str(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }
}

/// One frame: where its image is and its ground-truth camera-to-world pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub image: PathBuf,
    pub pose: Pose,
    /// The scene folder's name (`chess`, `KingsCollege`, …).
    pub scene: String,
    /// The recording the frame belongs to: 7-Scenes `seq-03` → 3, Cambridge `seq3/…` → 3, a
    /// COLMAP image in `images/<folder>/` → that folder's number (1 for images directly in
    /// `images/`).
    pub seq: u32,
    /// 7-Scenes: the number in `frame-000042` (42); the other layouts: the frame's position in
    /// its recording, by image name (0, 1, …).
    pub frame: u32,
}
