//! lieposenet: a pure-Rust engine for training camera-pose regression networks on CPUs.
//!
//! Data flows one way: [`data`] → [`model`] recorded on an [`autodiff::Tape`] → [`loss`]
//! (closed-form value and gradient, built on [`lie`]) → `Tape::backward` → [`optim`] →
//! [`io`] checkpoints and [`train`] metrics.

pub mod autodiff;
pub mod baseline;
pub mod bench;
pub mod data;
pub mod dist;
pub mod eval;
#[doc(hidden)]
pub mod fuzzing;
pub mod guard;
pub mod io;
pub mod lie;
pub mod lock;
pub mod loss;
pub mod memory;
pub mod metrics;
pub mod model;
pub mod nn;
pub mod ops;
pub mod optim;
pub mod params;
pub mod pool;
pub mod pose;
pub mod profile;
pub mod report;
pub mod seeds;
mod simd;
pub mod tensor;
pub mod train;
pub mod uncertainty;

pub use autodiff::{Tape, Var};
pub use params::{Gradients, ParamId, ParamStore};
pub use pose::Pose;
pub use tensor::Tensor;
