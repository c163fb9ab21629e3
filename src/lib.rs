//! lieposenet: a pure-Rust engine for training camera-pose regression networks on CPUs.
//!
//! Data flows one way: [`data`] → [`model`] recorded on a [`Tape`] → [`loss`] (closed-form
//! value and gradient, built on [`lie`]) → `Tape::backward` → [`optim`] → [`io`] checkpoints,
//! driven by [`run::Trainer`]. The modules form layers, each using only those before it:
//!
//! | layer | modules | errors |
//! |---|---|---|
//! | engine | [`tensor`], [`autodiff`], [`ops`], [`nn`], [`optim`], [`params`] (and the process settings [`memory`], [`pool`]) | panics on programmer errors only |
//! | domain | [`lie`], [`loss`], [`model`], [`data`], [`io`], [`pose`], [`metrics`], [`baseline`] | [`data::DataError`], [`io::IoError`], [`loss::FloorError`] |
//! | uncertainty | [`uncertainty`]: distributions, calibration, novelty, ranking, summaries | [`uncertainty::UncertaintyError`] |
//! | run | [`run`]: configuration, trainer, epoch loop, checkpoints, restore, predict, export, MPI, bench | [`run::RunError`] |
//! | report | [`report`]: Table I, figures, seed groups, `eval --uncertainty` | [`report::ReportError`] |
//!
//! The command line (`src/cli/`, in the binary) sits on top and is the only place that uses
//! `anyhow`. The kernels live in the `lieposenet-kernels` crate.
//!
//! # Public API
//! - Train: [`run::TrainConfig`] → [`run::Trainer::new`] → [`run::Trainer::run`]; restore a run
//!   with [`run::restore()`], predict with [`run::predict_json`], export with [`run::export()`].
//! - Build and run a network by hand: [`model::PoseNet`] (and [`model::PoseNetConfig`],
//!   [`model::Arch`], [`model::Activation`], [`model::Init`]) on a [`Tape`] of [`Tensor`]s with
//!   parameters in a [`ParamStore`]; [`optim::Adam`].
//! - Losses: [`loss::LossKind`] and [`loss::PoseLoss`]; SE(3)/SO(3) with Jacobians in [`lie`].
//! - Data: [`data::load_split`], [`data::Loader`], [`data::render_scene`] (synthetic scenes),
//!   [`data::holdout_split`]; weights and checkpoints in [`io`].
//! - Uncertainty: [`uncertainty::Frame`], [`uncertainty::Calibration`],
//!   [`uncertainty::FeatureNovelty`], [`uncertainty::Summary`].
//! - Reports: [`report::table()`], [`report::report`], [`report::uncertainty::report`].
//!
//! Everything else is `pub(crate)`. `fuzzing` (hidden) holds the fuzz targets' bodies, for
//! `fuzz/` and `tests/io/fuzz_replay.rs`.

// Engine: tensors, the tape, differentiable ops, layers, Adam.
pub mod autodiff;
pub use lieposenet_kernels::memory;
pub mod nn;
pub mod ops;
pub mod optim;
pub mod params;
pub mod pool;
mod profile;
mod simd;
pub mod tensor;
pub(crate) mod trace;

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
