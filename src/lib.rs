//! lieposenet: a pure-Rust engine for training camera-pose regression networks on CPUs.

pub mod lie;
pub mod loss;
pub mod metrics;
pub mod pose;

pub use pose::Pose;
