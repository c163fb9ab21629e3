//! Unit quaternions `[w, x, y, z]` and the rotation of a raw (unnormalised) network quaternion,
//! with its derivatives, normalisation included.

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3, Vector4};

use super::real::{lit, Real};
use super::{series, so3};

/// Below this norm the raw quaternion's derivative factor `1/|q|` is capped at `1/QUAT_NORM_MIN`,
/// so a collapsed network output gives a large but finite gradient (pointing the right way);
/// the rotation itself is still `q/|q|` for any `q ≠ 0`, and the identity for `q = 0`.
pub(crate) const QUAT_NORM_MIN: f64 = 1e-6;

/// A raw quaternion, normalised.
#[derive(Clone, Copy, Debug)]
pub struct Normalized<T: Real> {
    /// `q/|q|` (sign kept), or the identity if `q = 0` or not finite.
    pub q: Vector4<T>,
    /// `1 / max(|q|, QUAT_NORM_MIN)`: the factor in every derivative with respect to raw q.
    pub inv_norm: T,
}

/// Normalise a raw quaternion (see `QUAT_NORM_MIN` for the guard).
pub fn normalize<T: Real>(q: &Vector4<T>) -> Normalized<T> {
    let n = q.norm();
    let floor = lit::<T>(QUAT_NORM_MIN);
    if n > T::zero() && n.is_finite() {
        Normalized {
            q: q / n,
            inv_norm: T::one() / if n > floor { n } else { floor },
        }
    } else {
        Normalized {
            q: Vector4::new(T::one(), T::zero(), T::zero(), T::zero()),
            inv_norm: T::one() / floor,
        }
    }
}

/// Hamilton product `p ⊗ q`.
pub fn mul<T: Real>(p: &Vector4<T>, q: &Vector4<T>) -> Vector4<T> {
    let (pw, pv) = (p[0], Vector3::new(p[1], p[2], p[3]));
    let (qw, qv) = (q[0], Vector3::new(q[1], q[2], q[3]));
    let v = qv * pw + pv * qw + pv.cross(&qv);
    Vector4::new(pw * qw - pv.dot(&qv), v.x, v.y, v.z)
}

/// Conjugate (the inverse of a unit quaternion).
pub fn conj<T: Real>(q: &Vector4<T>) -> Vector4<T> {
    Vector4::new(q[0], -q[1], -q[2], -q[3])
}

/// Rotation matrix of a unit quaternion.
pub fn to_rotation<T: Real>(q: &Vector4<T>) -> Matrix3<T> {
    let (w, x, y, z) = (q[0], q[1], q[2], q[3]);
    let two = lit::<T>(2.0);
    let one = T::one();
    Matrix3::new(
        one - two * (y * y + z * z),
        two * (x * y - w * z),
        two * (x * z + w * y),
        two * (x * y + w * z),
        one - two * (x * x + z * z),
        two * (y * z - w * x),
        two * (x * z - w * y),
        two * (y * z + w * x),
        one - two * (x * x + y * y),
    )
}

/// Rotation of a raw quaternion, normalising it first.
pub fn raw_to_rotation<T: Real>(q: &Vector4<T>) -> Matrix3<T> {
    to_rotation(&normalize(q).q)
}

/// Unit quaternion of a rotation matrix (Shepperd: pivot on the largest of 4w², 4x², 4y², 4z² so
/// every branch divides by at least 1), with `w ≥ 0`.
pub fn from_rotation<T: Real>(r: &Matrix3<T>) -> Vector4<T> {
    let one = T::one();
    let tr = r.trace();
    let cand = [tr, r[(0, 0)], r[(1, 1)], r[(2, 2)]];
    let mut k = 0;
    for i in 1..4 {
        if cand[i] > cand[k] {
            k = i;
        }
    }
    let quarter = lit::<T>(0.25);
    let root = |v: T| (if v > T::zero() { v } else { T::zero() }).sqrt() * lit::<T>(2.0);
    let q = match k {
        0 => {
            let s = root(one + tr);
            Vector4::new(
                quarter * s,
                (r[(2, 1)] - r[(1, 2)]) / s,
                (r[(0, 2)] - r[(2, 0)]) / s,
                (r[(1, 0)] - r[(0, 1)]) / s,
            )
        }
        1 => {
            let s = root(one + r[(0, 0)] - r[(1, 1)] - r[(2, 2)]);
            Vector4::new(
                (r[(2, 1)] - r[(1, 2)]) / s,
                quarter * s,
                (r[(0, 1)] + r[(1, 0)]) / s,
                (r[(0, 2)] + r[(2, 0)]) / s,
            )
        }
        2 => {
            let s = root(one - r[(0, 0)] + r[(1, 1)] - r[(2, 2)]);
            Vector4::new(
                (r[(0, 2)] - r[(2, 0)]) / s,
                (r[(0, 1)] + r[(1, 0)]) / s,
                quarter * s,
                (r[(1, 2)] + r[(2, 1)]) / s,
            )
        }
        _ => {
            let s = root(one - r[(0, 0)] - r[(1, 1)] + r[(2, 2)]);
            Vector4::new(
                (r[(1, 0)] - r[(0, 1)]) / s,
                (r[(0, 2)] + r[(2, 0)]) / s,
                (r[(1, 2)] + r[(2, 1)]) / s,
                quarter * s,
            )
        }
    };
    let q = q / q.norm();
    if q[0] < T::zero() {
        -q
    } else {
        q
    }
}

/// `∂q̂/∂q` for `q̂ = q/|q|`: `(I − q̂q̂ᵀ)/|q|` (with the `QUAT_NORM_MIN` cap).
pub fn normalize_jacobian<T: Real>(q: &Vector4<T>) -> Matrix4<T> {
    let n = normalize(q);
    (Matrix4::identity() - n.q * n.q.transpose()) * n.inv_norm
}

/// Body-frame tangent of the raw quaternion: the 3×4 matrix `D` with
/// `R(q + dq) ≈ R(q)·exp((D dq)^)`, i.e. `D dq = 2·vec(q̂* ⊗ dq)/|q|`. The normalisation is
/// built in: `vec(q̂* ⊗ q̂) = 0`, so the radial direction maps to zero.
pub fn tangent_jacobian<T: Real>(q: &Vector4<T>) -> Matrix3x4<T> {
    let n = normalize(q);
    let (w, v) = (n.q[0], Vector3::new(n.q[1], n.q[2], n.q[3]));
    let mut d = Matrix3x4::zeros();
    d.set_column(0, &-v);
    let blk = Matrix3::identity() * w - so3::hat(&v);
    d.fixed_view_mut::<3, 3>(0, 1).copy_from(&blk);
    d * (n.inv_norm * lit::<T>(2.0))
}

/// `∂R/∂q_i` for the rotation of the raw quaternion `q`, normalisation included: `R·(D e_i)^`.
pub fn rotation_jacobian<T: Real>(q: &Vector4<T>) -> [Matrix3<T>; 4] {
    let r = raw_to_rotation(q);
    let d = tangent_jacobian(q);
    std::array::from_fn(|i| r * so3::hat(&d.column(i).into_owned()))
}

/// Quaternion exponential of a pure quaternion `(0, u)`: `(cos|u|, sin|u|·u/|u|)`. With the MapNet
/// convention `log q = θ/2·a`, this is the unit quaternion of a turn by `2|u|` about `u`.
pub fn exp_pure<T: Real>(u: &Vector3<T>) -> Vector4<T> {
    let n = u.norm();
    let v = u * series::a(n);
    Vector4::new(n.cos(), v.x, v.y, v.z)
}

/// MapNet's quaternion log after fixing the hemisphere (`q·sign(w)`): `arccos(w)·v/|v|`, zero for
/// `v = 0`. Computed as `atan2(|v|, |w|)·v/|v|`, equal for unit q and accurate near the identity
/// where `arccos` is not.
pub fn log_unit<T: Real>(q: &Vector4<T>) -> Vector3<T> {
    let q = if q[0] < T::zero() { -q } else { *q };
    let v = Vector3::new(q[1], q[2], q[3]);
    let vn = v.norm();
    let half = vn.atan2(q[0]);
    if vn > T::zero() {
        v * (half / vn)
    } else {
        Vector3::zeros()
    }
}
