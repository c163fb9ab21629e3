//! SE(3) in closed form, tangent vectors ordered `[ρ, φ]`.

use std::ops::Mul;

use nalgebra::{Matrix3, Matrix4, Matrix6, Vector3, Vector4, Vector6};

use super::real::{lit, Real};
use super::{quat, series, so3};
use crate::pose::Pose;

/// A rigid transform `x ↦ R x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Se3<T: Real> {
    pub r: Matrix3<T>,
    pub t: Vector3<T>,
}

fn split<T: Real>(xi: &Vector6<T>) -> (Vector3<T>, Vector3<T>) {
    (
        Vector3::new(xi[0], xi[1], xi[2]),
        Vector3::new(xi[3], xi[4], xi[5]),
    )
}

fn join<T: Real>(rho: &Vector3<T>, phi: &Vector3<T>) -> Vector6<T> {
    Vector6::new(rho.x, rho.y, rho.z, phi.x, phi.y, phi.z)
}

/// A 6×6 matrix from four 3×3 blocks `[[a, b], [c, d]]`.
fn blocks<T: Real>(a: &Matrix3<T>, b: &Matrix3<T>, c: &Matrix3<T>, d: &Matrix3<T>) -> Matrix6<T> {
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(a);
    m.fixed_view_mut::<3, 3>(0, 3).copy_from(b);
    m.fixed_view_mut::<3, 3>(3, 0).copy_from(c);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(d);
    m
}

impl<T: Real> Se3<T> {
    pub fn identity() -> Self {
        Se3 {
            r: Matrix3::identity(),
            t: Vector3::zeros(),
        }
    }

    pub fn new(r: Matrix3<T>, t: Vector3<T>) -> Self {
        Se3 { r, t }
    }

    /// From a unit quaternion `[w, x, y, z]` and a translation.
    pub fn from_quat(q: &Vector4<T>, t: Vector3<T>) -> Self {
        Se3 {
            r: quat::to_rotation(q),
            t,
        }
    }

    /// `exp([ρ, φ]) = (exp(φ), J_l(φ) ρ)`.
    pub fn exp(xi: &Vector6<T>) -> Self {
        let (rho, phi) = split(xi);
        Se3 {
            r: so3::exp(&phi),
            t: so3::left_jacobian(&phi) * rho,
        }
    }

    /// `log(R, t) = [J_l⁻¹(φ) t, φ]`, `φ = log(R)`, |φ| ≤ π.
    pub fn log(&self) -> Vector6<T> {
        let phi = so3::log(&self.r);
        join(&(so3::left_jacobian_inv(&phi) * self.t), &phi)
    }

    /// `self · other`.
    pub fn compose(&self, other: &Self) -> Self {
        Se3 {
            r: self.r * other.r,
            t: self.r * other.t + self.t,
        }
    }

    pub fn inverse(&self) -> Self {
        let rt = self.r.transpose();
        Se3 {
            r: rt,
            t: -(rt * self.t),
        }
    }

    /// Apply to a point.
    pub fn act(&self, p: &Vector3<T>) -> Vector3<T> {
        self.r * p + self.t
    }

    /// Adjoint for `[ρ, φ]`: `T exp(ξ) T⁻¹ = exp(Ad_T ξ)`, `Ad_T = [[R, t^R], [0, R]]`.
    pub fn adjoint(&self) -> Matrix6<T> {
        blocks(
            &self.r,
            &(so3::hat(&self.t) * self.r),
            &Matrix3::zeros(),
            &self.r,
        )
    }

    /// Homogeneous 4×4 matrix.
    pub fn matrix(&self) -> Matrix4<T> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.r);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.t);
        m
    }

    /// From a homogeneous 4×4 matrix (the bottom row is ignored).
    pub fn from_matrix(m: &Matrix4<T>) -> Self {
        Se3 {
            r: m.fixed_view::<3, 3>(0, 0).into_owned(),
            t: m.fixed_view::<3, 1>(0, 3).into_owned(),
        }
    }
}

impl Se3<f64> {
    /// From the project's pose type (the quaternion is normalised first).
    pub fn from_pose(p: &Pose) -> Self {
        let q = quat::normalize(&Vector4::from(p.q)).q;
        Se3::from_quat(&q, Vector3::from(p.t))
    }

    /// To the project's pose type (`w ≥ 0`).
    pub fn to_pose(&self) -> Pose {
        let q = quat::from_rotation(&self.r);
        Pose {
            t: self.t.into(),
            q: q.into(),
        }
    }
}

impl<T: Real> Mul for Se3<T> {
    type Output = Se3<T>;
    fn mul(self, rhs: Self) -> Self {
        self.compose(&rhs)
    }
}

/// The coupling block `Q(ρ, φ)` of the SE(3) left Jacobian (Barfoot, "State Estimation for
/// Robotics", eq. 7.86), with coefficients from `series` so it is accurate at every θ.
pub(crate) fn q_block<T: Real>(rho: &Vector3<T>, phi: &Vector3<T>) -> Matrix3<T> {
    let theta = phi.norm();
    let p = so3::hat(phi);
    let r = so3::hat(rho);
    let pr = p * r;
    let rp = r * p;
    let prp = pr * p;
    r * lit::<T>(0.5)
        + (pr + rp + prp) * series::c(theta)
        + (p * pr + rp * p - prp * lit::<T>(3.0)) * series::e(theta)
        + (prp * p + p * prp) * series::f(theta)
}

/// SE(3) left Jacobian `[[J_l(φ), Q], [0, J_l(φ)]]`: `exp(ξ + dξ) ≈ exp(𝒥_l dξ) exp(ξ)`.
pub fn left_jacobian<T: Real>(xi: &Vector6<T>) -> Matrix6<T> {
    let (rho, phi) = split(xi);
    let j = so3::left_jacobian(&phi);
    blocks(&j, &q_block(&rho, &phi), &Matrix3::zeros(), &j)
}

/// `𝒥_l⁻¹ = [[J⁻¹, −J⁻¹ Q J⁻¹], [0, J⁻¹]]`: `log(exp(ε) T) ≈ log T + 𝒥_l⁻¹(log T) ε`.
pub fn left_jacobian_inv<T: Real>(xi: &Vector6<T>) -> Matrix6<T> {
    let (rho, phi) = split(xi);
    let ji = so3::left_jacobian_inv(&phi);
    let q = q_block(&rho, &phi);
    blocks(&ji, &(-(ji * q * ji)), &Matrix3::zeros(), &ji)
}

/// `𝒥_r(ξ) = 𝒥_l(−ξ)`: `exp(ξ + dξ) ≈ exp(ξ) exp(𝒥_r dξ)`.
pub fn right_jacobian<T: Real>(xi: &Vector6<T>) -> Matrix6<T> {
    left_jacobian(&-xi)
}

/// `𝒥_r⁻¹(ξ) = 𝒥_l⁻¹(−ξ)`: `log(T exp(ε)) ≈ log T + 𝒥_r⁻¹(log T) ε`.
pub fn right_jacobian_inv<T: Real>(xi: &Vector6<T>) -> Matrix6<T> {
    left_jacobian_inv(&-xi)
}
