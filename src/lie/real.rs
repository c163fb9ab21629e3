//! The scalar types the geometry is generic over, kept out of `lie/mod.rs` so that its
//! submodules never import their parent.

use nalgebra::RealField;

/// The scalar types the geometry works in (`f32`, `f64`).
pub trait Real: RealField + Copy {}
impl<T: RealField + Copy> Real for T {}

/// An `f64` literal in the working precision.
#[inline]
pub(crate) fn lit<T: Real>(x: f64) -> T {
    nalgebra::convert(x)
}
