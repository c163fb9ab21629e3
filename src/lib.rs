//! lieposenet: a pure-Rust engine for training camera-pose regression networks on CPUs.

pub mod autodiff;
pub mod model;
pub mod nn;
pub mod ops;
pub mod optim;
pub mod params;
pub mod lie;
pub mod loss;
pub mod metrics;
pub mod data;
pub mod io;
pub mod pose;
pub mod report;
pub mod tensor;

pub use autodiff::{Tape, Var};
pub use params::{Gradients, ParamId, ParamStore};
pub use pose::Pose;
pub use tensor::Tensor;
