//! The synthetic scene's parameters ([`SynthConfig`]) and what a render wrote ([`SynthSummary`]).

use crate::data::sample::Split;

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
    /// 7-Scenes: one closed scan route (see `scan_route`) walked from a random starting point,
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

    pub(super) fn validate(&self) -> Result<(), SynthConfigError> {
        if self.width == 0 || self.height == 0 {
            return Err(SynthConfigError::EmptyImage);
        }
        if self.frames_per_sequence == 0 || self.test_frames_per_sequence == Some(0) {
            return Err(SynthConfigError::NoFrames);
        }
        if self.train_sequences == 0 || self.test_sequences == 0 {
            return Err(SynthConfigError::NoSequences);
        }
        if self.train_sequences + self.test_sequences > 99 {
            return Err(SynthConfigError::TooManySequences);
        }
        if self.supersample == 0 || self.supersample > 8 {
            return Err(SynthConfigError::Supersample);
        }
        if self.room.iter().any(|&v| !(v.is_finite() && v >= 2.0)) {
            return Err(SynthConfigError::Room);
        }
        Ok(())
    }
}

/// What `render_scene` wrote.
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

/// Why a [`SynthConfig`] cannot be rendered.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SynthConfigError {
    #[error("image width and height must be positive")]
    EmptyImage,
    #[error("frames_per_sequence must be positive")]
    NoFrames,
    #[error("need at least one train and one test sequence")]
    NoSequences,
    #[error("at most 99 sequences (seq-01 … seq-99)")]
    TooManySequences,
    #[error("supersample must be in 1..=8")]
    Supersample,
    #[error("room dimensions must be finite and at least 2 m")]
    Room,
}
