//! Lie geometry for pose losses: unit quaternions, SO(3) and SE(3).
//!
//! Everything is generic over [`Real`] (any nalgebra `RealField + Copy`, i.e. `f32` and `f64`).
//! Conventions, fixed project-wide:
//! - quaternions are `[w, x, y, z]` (scalar first) in a `Vector4`;
//! - SE(3) tangent vectors are ordered `[ρ, φ]` (translation part first), with
//!   `exp([ρ, φ]) = (exp_SO3(φ), J_l(φ)·ρ)` and so `log(R, t) = [J_l⁻¹(φ)·t, log_SO3(R)]`;
//! - Jacobians: `exp(ξ + dξ) ≈ exp(J_l(ξ)·dξ)·exp(ξ) ≈ exp(ξ)·exp(J_r(ξ)·dξ)`.
//!
//! Numerics: every coefficient function of θ (sin θ/θ, (1−cos θ)/θ², …) is evaluated by its
//! Taylor series for θ < 2 and in closed form above (see `series.rs`), so neither precision loses
//! accuracy to cancellation near θ = 0; SO(3) log takes θ from `atan2(sin, cos)` and, near θ = π,
//! the axis from the symmetric part of R. All Jacobians are closed-form and finite on 0 ≤ θ ≤ π.

pub mod quat;
mod real;
pub mod se3;
pub(crate) mod series;
pub mod so3;

pub use real::Real;
pub use se3::Se3;
