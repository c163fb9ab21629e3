//! lieposenet: a pure-Rust engine for training camera-pose regression networks on CPUs.

pub mod io;
pub mod pose;
pub mod tensor;

pub use pose::Pose;
pub use tensor::Tensor;
