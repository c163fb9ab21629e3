//! lieposenet: a pure-Rust engine for training camera-pose regression networks on CPUs.

pub mod data;
pub mod pose;

pub use pose::Pose;
