//! `metrics.json`: one serde type, shared by the trainer that writes it and every reader
//! (`report`, the seed groups of `eval` and `report`).
//!
//! The file is written through a [`serde_json::Value`], whose maps sort their keys, so its
//! bytes do not depend on the order of the fields below. A non-finite number is written as
//! `null` (JSON has no NaN) and read back as NaN.

use crate::baseline::Baseline;
use serde::{Deserialize, Deserializer, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Name of the file in a run folder.
pub const METRICS_FILE: &str = "metrics.json";

/// Test-split errors after one epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    #[serde(default = "nan", deserialize_with = "number_or_null")]
    pub train_loss: f64,
    #[serde(deserialize_with = "number_or_null")]
    pub median_t_m: f64,
    #[serde(deserialize_with = "number_or_null")]
    pub median_r_deg: f64,
    /// Per scene: (median translation m, median rotation °).
    #[serde(default, deserialize_with = "scene_medians")]
    pub scenes: BTreeMap<String, (f64, f64)>,
    #[serde(default = "nan", deserialize_with = "number_or_null")]
    pub epoch_seconds: f64,
    #[serde(default = "nan", deserialize_with = "number_or_null")]
    pub train_img_per_s: f64,
    /// Batches skipped for a non-finite loss or gradient (`--skip-nonfinite`).
    #[serde(default)]
    pub skipped_batches: usize,
}

impl EpochMetrics {
    /// The medians `(m, °)`, each `None` where it is not finite (a diverged epoch).
    pub fn medians(&self) -> (Option<f64>, Option<f64>) {
        let f = |x: f64| x.is_finite().then_some(x);
        (f(self.median_t_m), f(self.median_r_deg))
    }
}

/// The whole file. `C` is the run's configuration: the trainer writes its `TrainConfig`;
/// readers take it as JSON (they compare configurations, and files written by older versions
/// lack newer fields).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MetricsFile<C = serde_json::Value> {
    #[serde(default)]
    pub config: C,
    /// The loss's name (also in `config`; kept at the top for readers of the file).
    #[serde(default = "unknown_loss")]
    pub loss: String,
    pub epochs: Vec<EpochMetrics>,
    /// The constant mean-pose predictor on the run's test split.
    #[serde(default)]
    pub constant_baseline: Option<Baseline>,
}

/// Why a run's `metrics.json` could not be read.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    // The cause is in the message and not a `source`, so `{:#}` prints it once.
    #[error("reading {}: {cause}", file.display())]
    Read {
        file: PathBuf,
        cause: std::io::Error,
    },
    #[error("{}: not a metrics file: {cause}", file.display())]
    Parse {
        file: PathBuf,
        cause: serde_json::Error,
    },
}

impl MetricsFile {
    /// Reads and parses `RUN/metrics.json`.
    pub fn read(run: &Path) -> Result<MetricsFile, MetricsError> {
        let file = run.join(METRICS_FILE);
        let text = std::fs::read_to_string(&file).map_err(|cause| MetricsError::Read {
            file: file.clone(),
            cause,
        })?;
        serde_json::from_str(&text).map_err(|cause| MetricsError::Parse { file, cause })
    }
}

impl<C: Serialize> MetricsFile<C> {
    /// The file's text: pretty JSON with sorted keys.
    pub fn to_json(&self) -> serde_json::Result<String> {
        serde_json::to_string_pretty(&serde_json::to_value(self)?)
    }
}

fn nan() -> f64 {
    f64::NAN
}

fn unknown_loss() -> String {
    "?".into()
}

/// A number, or `null` (what serde_json writes for NaN) as NaN; a missing field stays an error
/// unless the field has a default.
fn number_or_null<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

fn scene_medians<'de, D: Deserializer<'de>>(
    d: D,
) -> Result<BTreeMap<String, (f64, f64)>, D::Error> {
    let m = BTreeMap::<String, (Option<f64>, Option<f64>)>::deserialize(d)?;
    Ok(m.into_iter()
        .map(|(k, (t, r))| (k, (t.unwrap_or(f64::NAN), r.unwrap_or(f64::NAN))))
        .collect())
}
