//! SO(3): hat/vee, exp/log and the left/right Jacobians with their inverses.

use nalgebra::{Matrix3, Vector3};

use super::real::{lit, Real};
use super::series;

/// `φ^`, the skew matrix with `φ^ v = φ × v`.
pub fn hat<T: Real>(v: &Vector3<T>) -> Matrix3<T> {
    Matrix3::new(
        T::zero(),
        -v.z,
        v.y,
        v.z,
        T::zero(),
        -v.x,
        -v.y,
        v.x,
        T::zero(),
    )
}

/// Inverse of [`hat`]; reads the skew part `(M − Mᵀ)/2`, so it is exact for skew input and
/// well defined for any matrix.
pub fn vee<T: Real>(m: &Matrix3<T>) -> Vector3<T> {
    Vector3::new(
        m[(2, 1)] - m[(1, 2)],
        m[(0, 2)] - m[(2, 0)],
        m[(1, 0)] - m[(0, 1)],
    ) * lit::<T>(0.5)
}

/// `exp(φ^) = I + (sin θ/θ) φ^ + ((1 − cos θ)/θ²) φ^φ^`.
pub fn exp<T: Real>(phi: &Vector3<T>) -> Matrix3<T> {
    let theta = phi.norm();
    let p = hat(phi);
    Matrix3::identity() + p * series::a(theta) + p * p * series::b(theta)
}

/// Rotation angle θ ∈ [0, π] of R, as `atan2(|vee(R − Rᵀ)|/2·…, (tr R − 1)/2)`: accurate at both
/// ends, unlike `acos` (flat at 0) or `asin` (flat at π/2 and wrong past it).
pub fn angle<T: Real>(r: &Matrix3<T>) -> T {
    let s = vee(r);
    let c = (r.trace() - T::one()) * lit::<T>(0.5);
    scaled_norm(&s).atan2(c)
}

/// `log(R)` with |φ| = θ ∈ [0, π].
///
/// For cos θ > −½ (θ < 2π/3), φ = θ·s/|s| with s = vee(R) = sin θ·a: sin θ ≥ 0.41·θ there, so
/// the direction s/|s| carries s's rounding unamplified, and at tiny θ both θ (from atan2) and
/// the direction keep full relative accuracy. Past that, sin θ → 0 makes s useless for the axis, so
/// the axis comes from the symmetric part, `(R + Rᵀ)/2 − cos θ·I = (1 − cos θ)·aaᵀ` with
/// 1 − cos θ ≥ 3/2, taking its column with the largest diagonal; s only decides the sign.
/// At exactly θ = π both signs are correct and either may come back.
pub fn log<T: Real>(r: &Matrix3<T>) -> Vector3<T> {
    let s = vee(r);
    let c = (r.trace() - T::one()) * lit::<T>(0.5);
    let sn = scaled_norm(&s);
    let theta = sn.atan2(c);
    if c > lit::<T>(-0.5) {
        // θ·s/|s| rather than s/(sin θ/θ): equal for a rotation, and |φ| = θ ≤ π for any input.
        return if sn > T::zero() {
            // θ/|s| overflows for a subnormal |s| (a non-rotation input with trace 1, found by
            // fuzzing); then normalise first.
            let k = theta / sn;
            if k.is_finite() {
                s * k
            } else {
                (s / sn) * theta
            }
        } else {
            Vector3::zeros()
        };
    }
    let m = (r + r.transpose()) * lit::<T>(0.5) - Matrix3::identity() * c;
    let mut k = 0;
    for i in 1..3 {
        if m[(i, i)] > m[(k, k)] {
            k = i;
        }
    }
    let col: Vector3<T> = m.column(k).into_owned();
    let n = col.norm();
    // Only a matrix far from a rotation (or NaN) leaves col = 0; fall back rather than divide by 0.
    let mut axis = if n > T::zero() {
        col / n
    } else if sn > T::zero() {
        s / sn
    } else {
        Vector3::x()
    };
    if axis.dot(&s) < T::zero() {
        axis = -axis;
    }
    axis * theta
}

/// |v| without underflow for tiny v (a 1e-300 rotation keeps its size).
fn scaled_norm<T: Real>(v: &Vector3<T>) -> T {
    let m = v.amax();
    if m > T::zero() {
        (v / m).norm() * m
    } else {
        T::zero()
    }
}

/// Left Jacobian `J_l(φ) = I + ((1 − cos θ)/θ²) φ^ + ((θ − sin θ)/θ³) φ^φ^`.
pub fn left_jacobian<T: Real>(phi: &Vector3<T>) -> Matrix3<T> {
    let theta = phi.norm();
    let p = hat(phi);
    Matrix3::identity() + p * series::b(theta) + p * p * series::c(theta)
}

/// `J_l⁻¹(φ) = I − ½ φ^ + ((1 − (θ/2)cot(θ/2))/θ²) φ^φ^`; finite for θ < 2π.
pub fn left_jacobian_inv<T: Real>(phi: &Vector3<T>) -> Matrix3<T> {
    let theta = phi.norm();
    let p = hat(phi);
    Matrix3::identity() - p * lit::<T>(0.5) + p * p * series::d(theta)
}

/// `J_r(φ) = J_l(−φ)`.
pub fn right_jacobian<T: Real>(phi: &Vector3<T>) -> Matrix3<T> {
    left_jacobian(&-phi)
}

/// `J_r⁻¹(φ) = J_l⁻¹(−φ)`.
pub fn right_jacobian_inv<T: Real>(phi: &Vector3<T>) -> Matrix3<T> {
    left_jacobian_inv(&-phi)
}
