//! [`RunError`]: why training, restoring, predicting, exporting or benchmarking a run failed.
//!
//! Each message names the file or folder concerned. Where a cause is kept as the error's
//! [`source`](std::error::Error::source), the message leaves it out: the command line prints
//! the whole chain (`{:#}`), "message: cause", and would otherwise show the cause twice.

use super::guard::NonFinite;
use crate::data::{DataError, HoldoutError};
use crate::io::IoError;
use crate::loss::FloorError;
use crate::uncertainty::UncertaintyError;
use std::path::PathBuf;

/// Why a run could not go on.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    // Files, checkpoints and weights.
    #[error(transparent)]
    Io(#[from] IoError),
    /// A file-system operation on `path` (`action`: "cannot create the run folder", …).
    #[error("{}: {action}", path.display())]
    File {
        path: PathBuf,
        action: &'static str,
        source: std::io::Error,
    },
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// A JSON part of a checkpoint that does not parse (`what`: "invalid training
    /// configuration", …).
    #[error("{}: {what}", path.display())]
    StoredJson {
        path: PathBuf,
        what: &'static str,
        source: serde_json::Error,
    },
    /// A JSON entry of the checkpoint being resumed (`what`: "metrics history", …).
    #[error("checkpoint: {what}")]
    CheckpointJson {
        what: &'static str,
        source: serde_json::Error,
    },
    /// The checkpoint being resumed could not be applied.
    #[error("{}: cannot resume", path.display())]
    Resume {
        path: PathBuf,
        source: Box<RunError>,
    },
    /// Weights in `path` that do not fit the network (or a network that cannot be built from
    /// the configuration stored there).
    #[error("{}: {reason}", path.display())]
    Weights { path: PathBuf, reason: String },
    /// The weights of the checkpoint being resumed do not fit the network.
    #[error("--precision bf16: {0}")]
    Precision(String),
    #[error("checkpoint: {0}")]
    CheckpointWeights(String),
    #[error("checkpoint lacks loss parameter {0}")]
    MissingLossParam(String),
    /// A stored loss parameter of the wrong length; `at` is the file, or `checkpoint`.
    #[error("{at}: loss parameter {name} has {got} values, the loss {loss} needs {need}")]
    LossParamSize {
        at: String,
        name: String,
        got: usize,
        loss: String,
        need: usize,
    },
    #[error("checkpoint: Adam moments are out of order at {0}")]
    AdamOrder(String),
    #[error(
        "checkpoint: `epoch_progress` is for epoch {progress} but {complete} epochs are complete"
    )]
    ProgressEpoch { progress: usize, complete: usize },
    /// The novelty term stored in `path` is malformed.
    #[error("{}: {problem}", path.display())]
    Novelty {
        path: PathBuf,
        problem: UncertaintyError,
    },
    #[error(
        "{}: the stored novelty bank has {dim} features per frame, the network's last layer reads {want}",
        path.display()
    )]
    NoveltyDim {
        path: PathBuf,
        dim: usize,
        want: usize,
    },
    // The run's configuration and data.
    #[error("--loss-lr must be a positive finite number (got {0})")]
    LossLr(f64),
    #[error("batch must be ≥ 1 and size ≥ 32 (got batch {batch}, size {size})")]
    BatchOrSize { batch: usize, size: usize },
    #[error(transparent)]
    Floor(#[from] FloorError),
    /// The network configuration was refused.
    #[error("{0}")]
    Network(String),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Holdout(#[from] HoldoutError),
    #[error("{}: the train or test split is empty", data.display())]
    EmptySplit { data: PathBuf },
    #[error("the global batch ({batch}) must be at least the number of ranks ({ranks})")]
    BatchBelowRanks { batch: usize, ranks: usize },
    // The training loop.
    #[error(
        "{}: the checkpoint stopped at batch {step} of epoch {epoch}, but this build shuffles \
         that epoch differently (or it has fewer than {step} batches)",
        out.display()
    )]
    ShuffleChanged {
        out: PathBuf,
        step: usize,
        epoch: usize,
    },
    #[error("the loader ended early")]
    LoaderEndedEarly,
    /// A NaN or infinity in a training step; the loop matches this variant to skip the batch.
    #[error(transparent)]
    NonFinite(#[from] NonFinite),
    /// A non-finite step without `--skip-nonfinite`: where, what, and the batch's frames.
    #[error(
        "{at}: {what}; the weights were not updated (the last checkpoint in {} is intact). The \
         batch's frames: {frames}. Lower the learning rate, check these frames' poses, or pass \
         --skip-nonfinite to skip such batches (counted in metrics.json)",
        out.display()
    )]
    Diverged {
        at: String,
        what: NonFinite,
        out: PathBuf,
        frames: String,
    },
    #[error("no gradient reached {0}")]
    NoGradient(String),
    // The run folder's lock, `export`, the ranks of a data-parallel run, `bench`.
    #[error(
        "{}: the run folder is in use by another training run ({holder}); wait for it to finish \
         or use another --out",
        dir.display()
    )]
    InUse { dir: PathBuf, holder: String },
    #[error(
        "{}: the lock file is a symbolic link; taking the lock would write where it points \
         (remove it: the next run makes a plain one)",
        path.display()
    )]
    LockIsLink { path: PathBuf },
    #[error("{}: cannot lock: {reason}", path.display())]
    Lock {
        path: PathBuf,
        reason: std::io::Error,
    },
    #[error(
        "{}: cannot tell the output format from {}; export writes {} files (name the output \
         model.safetensors or model.pth)",
        out.display(),
        match ext {
            Some(e) => format!("the extension `.{e}`"),
            None => "a name without an extension".to_string(),
        },
        expected
    )]
    ExportFormat {
        out: PathBuf,
        ext: Option<String>,
        /// The extensions export writes.
        expected: &'static str,
    },
    #[error(
        "started as one of {0} MPI ranks, but this build has no MPI support: rebuild with \
         `cargo build --release --features mpi` (needs the system's OpenMPI: apt-get install \
         libopenmpi-dev openmpi-bin libclang-dev)"
    )]
    NoMpi(usize),
    /// Starting MPI failed.
    #[error("{0}")]
    Mpi(String),
    #[error(
        "{when}: the weights of {ranks} differ from rank 0's ({root:016x}); the ranks have diverged"
    )]
    RanksDiverged {
        when: String,
        ranks: String,
        root: u64,
    },
    #[error("threads: {0}")]
    Threads(rayon::ThreadPoolBuildError),
    #[error("bench --epoch needs --data DIR (render one with `lieposenet synth`)")]
    BenchNeedsData,
}

/// Results of this layer.
pub type Result<T, E = RunError> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    /// The command line prints `{:#}`: each cause kept as a source appears once, after the
    /// message that wraps it.
    #[test]
    fn the_chain_names_each_cause_once() {
        let gone = std::io::Error::new(std::io::ErrorKind::NotFound, "gone");
        let e = RunError::Resume {
            path: "run/checkpoint.safetensors".into(),
            source: Box::new(RunError::File {
                path: "run".into(),
                action: "cannot create the run folder",
                source: gone,
            }),
        };
        assert_eq!(e.to_string(), "run/checkpoint.safetensors: cannot resume");
        assert_eq!(
            format!("{:#}", anyhow::Error::from(e)),
            "run/checkpoint.safetensors: cannot resume: run: cannot create the run folder: gone"
        );
    }

    #[test]
    fn a_non_finite_step_is_its_own_variant_with_its_message() {
        let e: RunError = NonFinite {
            what: "the loss value (NaN)".into(),
        }
        .into();
        assert_eq!(
            e.to_string(),
            "the loss value (NaN) is not finite (NaN or infinity)"
        );
        assert!(matches!(e, RunError::NonFinite(_)));
    }
}
