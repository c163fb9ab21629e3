//! Ops and their PyTorch fixtures: gradient checks, fused ops against unfused chains, the
//! committed torch fixtures, and the `.pth` export read by PyTorch.
//!
//! One test binary for the area (each binary costs a link); the files are its modules.

#[path = "../common/mod.rs"]
mod common;

mod ops_fused;
mod ops_gradcheck;
mod pth_export;
mod torch_fixtures;
