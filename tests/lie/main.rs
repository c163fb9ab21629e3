//! Lie groups and the pose losses: SO(3)/SE(3) properties, Jacobians, a Sophus reference and
//! 50-digit mpmath references (the lie-full value too); the losses' gradients and properties.
//!
//! One test binary for the area (each binary costs a link); the files are its modules.

#[path = "../common/mod.rs"]
mod common;

mod lie_jacobians;
mod lie_mpmath;
mod lie_props;
mod lie_reference;
mod loss_grad;
mod loss_props;
