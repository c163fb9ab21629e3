//! `metrics.json`: one serde type, shared by the trainer that writes it and every reader.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Test-split errors after one epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub train_loss: f64,
    pub median_t_m: f64,
    pub median_r_deg: f64,
    /// Per scene: (median translation m, median rotation °).
    pub scenes: BTreeMap<String, (f64, f64)>,
    pub epoch_seconds: f64,
    pub train_img_per_s: f64,
    /// Batches skipped for a non-finite loss or gradient (`--skip-nonfinite`).
    #[serde(default)]
    pub skipped_batches: usize,
}
