//! lieposenet: a pure-Rust engine for training camera-pose regression networks on CPUs.
//!
//! Data flows one way: [`data`] → [`model`] recorded on an [`autodiff::Tape`] → [`loss`]
//! (closed-form value and gradient, built on [`lie`]) → `Tape::backward` → [`optim`] →
//! [`io`] checkpoints and [`train`] metrics.
//!
//! Errors are typed in the library, each layer's wrapping those of the layers below it: the
//! domain modules return their own ([`io::IoError`], [`data::DataError`], …),
//! [`uncertainty`] returns [`uncertainty::UncertaintyError`], [`run`] returns
//! [`run::RunError`] and [`report`] returns [`report::ReportError`]. Only the command line
//! (`src/cli/`) uses `anyhow`, and prints an error with its chain of causes.

// Engine: tensors, the tape, differentiable ops, layers, Adam.
pub mod autodiff;
pub mod memory;
pub mod nn;
pub mod ops;
pub mod optim;
pub mod params;
pub mod pool;
pub mod profile;
mod simd;
pub mod tensor;

// Domain: SE(3), the pose losses, ResNet/PoseNet, datasets, weights and checkpoints, metrics.
pub mod baseline;
pub mod data;
pub mod io;
pub mod lie;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod pose;

// Uncertainty: library code on arrays of frames.
pub mod uncertainty;

// Running: trainer, checkpoints, restore, predict, MPI, bench.
pub mod run;

// Reports: Table I, figures, seed groups, `eval --uncertainty`.
pub mod report;

#[doc(hidden)]
pub mod fuzzing;

pub use autodiff::{Tape, Var};
pub use params::{Gradients, ParamId, ParamStore};
pub use pose::Pose;
pub use tensor::Tensor;
