//! [`ReportError`]: why a table, a figure or an uncertainty report could not be made.
//!
//! As in [`crate::run::RunError`], a message leaves out the cause it keeps as its source: the
//! command line prints the chain (`{:#}`).

use crate::data::{DataError, HoldoutError};
use crate::io::IoError;
use crate::run::metrics_file::MetricsError;
use crate::run::RunError;
use crate::uncertainty::UncertaintyError;
use std::path::PathBuf;

/// Why a report failed.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    /// Restoring a trained run or predicting with it. (Boxed, as is `Io`: both are large and
    /// would make every result of this layer larger.)
    #[error(transparent)]
    Run(Box<RunError>),
    /// Reading or writing a checkpoint or an output file.
    #[error(transparent)]
    Io(Box<IoError>),
    // The runs' data and metrics.
    /// Reading a data split.
    #[error(transparent)]
    Data(#[from] DataError),
    /// Holding training frames out as the run did.
    #[error(transparent)]
    Holdout(#[from] HoldoutError),
    #[error("report: no run folders given")]
    NoRuns,
    #[error("report: the bar-chart epoch must be at least 1 (epochs count from 1)")]
    BarEpochZero,
    /// Reading a run's `metrics.json`.
    #[error(transparent)]
    Metrics(#[from] MetricsError),
    #[error("{}: the run has no epochs (\"epochs\" is empty), nothing to plot", file.display())]
    NoEpochs { file: PathBuf },
    #[error("{}: epoch {epoch} appears twice", file.display())]
    EpochTwice { file: PathBuf, epoch: usize },
    // Figures.
    #[error("creating output folder {}", path.display())]
    OutputFolder {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("encoding {}", path.display())]
    Encode {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("writing {}: {reason}", path.display())]
    Write {
        path: PathBuf,
        reason: std::io::Error,
    },
    #[error("{}: figure buffer of the wrong size", path.display())]
    FigureBuffer { path: PathBuf },
    #[error("the figures' built-in font (src/report/fonts/DejaVuSansMono.ttf) could not be read")]
    Font,
    /// plotters failed; `reason` is its error's debug form (its display says less).
    #[error("{}: cannot draw: {reason}", path.display())]
    Draw { path: PathBuf, reason: String },
    // `eval --uncertainty` and its figures.
    /// Fitting or storing the calibration or the novelty term.
    #[error(transparent)]
    Uncertainty(#[from] UncertaintyError),
    /// `eval --uncertainty` on a loss without Σ.
    #[error("{loss} predicts no covariance")]
    NoCovariance { loss: String },
    #[error(
        "{}: the run kept no training frames out (train it with --holdout 0.2 or --calibrate-folds 3 to calibrate)",
        run.display()
    )]
    NoHeldOut { run: PathBuf },
    /// A `train --calibrate-folds` run's `folds/` folder without two usable fold runs.
    #[error(
        "{}: {problem}; refitting a `train --calibrate-folds` run needs its fold runs \
         fold-1, fold-2, … (train it again with --calibrate-folds K)",
        dir.display()
    )]
    FoldRuns { dir: PathBuf, problem: String },
    /// The novelty term could not be fitted on `run`'s frames.
    #[error("{}: {problem}", run.display())]
    Novelty {
        run: PathBuf,
        problem: UncertaintyError,
    },
    /// Writing JSON (a summary, a run's configuration).
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    #[error("{}: cannot read: {reason}", path.display())]
    ReadSummary {
        path: PathBuf,
        reason: std::io::Error,
    },
    #[error("{}: invalid uncertainty summary: {reason}", path.display())]
    BadSummary {
        path: PathBuf,
        reason: serde_json::Error,
    },
}

impl From<RunError> for ReportError {
    fn from(e: RunError) -> Self {
        ReportError::Run(Box::new(e))
    }
}

impl From<IoError> for ReportError {
    fn from(e: IoError) -> Self {
        ReportError::Io(Box::new(e))
    }
}

/// Results of this layer.
pub type Result<T, E = ReportError> = std::result::Result<T, E>;
