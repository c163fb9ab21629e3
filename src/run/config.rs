//! What a training run depends on ([`TrainConfig`], stored in every checkpoint) and how it
//! behaves under faults ([`RunOptions`], not part of its identity).

use crate::data::{DataFormat, Layout};
use crate::loss::LossKind;
use crate::model::{Activation, Arch, Init, PoseNetConfig};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Everything a run depends on; stored in each checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub data: PathBuf,
    pub scenes: Vec<String>,
    /// The data's layout (`--format`); `None`: detected per scene.
    #[serde(default)]
    pub format: Option<DataFormat>,
    /// COLMAP scenes without `test.txt`: every Nth image by name is a test image.
    #[serde(default = "default_test_every")]
    pub test_every: usize,
    pub loss: LossKind,
    pub arch: Arch,
    /// The convolutions' arithmetic (`--precision`); runs saved before it existed are fp32.
    #[serde(default)]
    pub precision: super::precision::Precision,
    pub hidden: usize,
    pub activation: Activation,
    pub dropout: f32,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Shorter image side after resizing.
    pub size: usize,
    pub seed: u64,
    pub pretrained: Option<PathBuf>,
    /// Read a `--pretrained` `.pth` even if its pickle names globals a state dict does not need.
    #[serde(default)]
    pub allow_pickle_globals: bool,
    /// StepLR: halve (`lr_gamma`) every `lr_step` epochs; 0 = constant.
    pub lr_step: usize,
    pub lr_gamma: f64,
    pub jitter: bool,
    pub out: PathBuf,
    /// Initial weights when not loading `pretrained`: torchvision's scheme or the reference
    /// code's (see [`crate::model::init`]).
    #[serde(default)]
    pub init: Init,
    /// Data-parallel runs: batch-norm statistics over the whole global batch (every rank's
    /// shard) instead of each rank's own.
    #[serde(default)]
    pub sync_bn: bool,
    /// Decode every batch from disk, as for a dataset too large to cache (the epoch benchmark
    /// times this, like PyTorch's DataLoader); otherwise datasets under 2 GB of pixels are decoded
    /// once and kept.
    #[serde(default)]
    pub stream: bool,
    /// lie-full: initial value of the learned variance floor `loss.base` (None: the loss's own
    /// default, the reference's −3). See `docs/uncertainty.md` for why the CLI starts it lower.
    #[serde(default)]
    pub floor_init: Option<f32>,
    /// Share of each training sequence kept out of training (see `calib_holdout_blocks`), for
    /// fitting the covariance calibration (`eval --uncertainty --calibrate`); 0 trains on
    /// everything.
    #[serde(default)]
    pub calib_holdout: f64,
    /// Held-out runs per sequence (see [`crate::data::holdout_split`]); runs saved before
    /// it was recorded held out one, their sequences' ends.
    #[serde(default = "legacy_holdout_blocks")]
    pub calib_holdout_blocks: usize,
    /// Training recordings `(scene, sequence)` left out of this run: one fold of
    /// `train --calibrate-folds`, whose model then scores them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub exclude_recordings: Vec<crate::data::Recording>,
    /// Learning rate of the loss's own parameters (lie-full's variance floor, PoseNet-learned's
    /// s_x / s_q); None: the network's (the reference's single group). Adam moves a parameter
    /// by about its lr per step whatever its gradient, so at the network's 1e-4 a floor started
    /// at −3 cannot reach the error scale in a few hundred steps.
    #[serde(default)]
    pub loss_lr: Option<f64>,
}

fn default_test_every() -> usize {
    crate::data::layout::DEFAULT_TEST_EVERY
}

impl TrainConfig {
    /// How the run reads `data`.
    pub fn layout(&self) -> Layout {
        Layout {
            format: self.format,
            test_every: self.test_every,
        }
    }
}

fn legacy_holdout_blocks() -> usize {
    crate::data::HOLDOUT_BLOCKS_LEGACY
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            data: PathBuf::new(),
            scenes: vec![],
            format: None,
            test_every: default_test_every(),
            loss: LossKind::LieFull,
            arch: Arch::ResNet34,
            precision: super::precision::Precision::Fp32,
            hidden: 2048,
            activation: Activation::Relu,
            dropout: 0.0,
            epochs: 10,
            batch: 64,
            lr: 1e-4,
            weight_decay: 5e-4,
            size: 256,
            seed: 0,
            pretrained: None,
            allow_pickle_globals: false,
            lr_step: 0,
            lr_gamma: 0.5,
            jitter: false,
            out: PathBuf::from("runs/run"),
            init: Init::Torchvision,
            sync_bn: false,
            stream: false,
            floor_init: None,
            calib_holdout: 0.0,
            calib_holdout_blocks: crate::data::HOLDOUT_BLOCKS,
            exclude_recordings: Vec::new(),
            loss_lr: None,
        }
    }
}

/// Per scene: (median translation error in m, median rotation error in °).
impl TrainConfig {
    /// The network this configuration trains, with `outputs` outputs (the loss's).
    pub fn network(&self, outputs: usize) -> PoseNetConfig {
        PoseNetConfig {
            arch: self.arch,
            hidden: self.hidden,
            activation: self.activation,
            dropout: self.dropout,
            outputs,
        }
    }
}

/// How a run behaves under faults; not part of the run's identity (not in the checkpoint).
#[derive(Clone, Debug, PartialEq)]
pub struct RunOptions {
    /// A mid-epoch checkpoint every N training steps (`Some(0)`: only at epoch ends); `None`:
    /// one after each `checkpoint_minutes` of training.
    pub checkpoint_every: Option<usize>,
    pub checkpoint_minutes: f64,
    /// Skip (and count) a batch whose loss or gradient is not finite, instead of stopping.
    pub skip_nonfinite: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            checkpoint_every: None,
            checkpoint_minutes: 10.0,
            skip_nonfinite: false,
        }
    }
}
