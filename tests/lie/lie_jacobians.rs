//! Every analytic Jacobian of the Lie module against a central finite difference in f64.
//!
//! Step h = 1e-6. Error budget of a central difference: rounding ≈ ε·|f|/h ≈ 2.2e-16·10/1e-6
//! ≈ 2e-9 (|f| ≤ ~10 here), truncation h²·|f'''|/6 ≈ 1e-12·|f'''|. Tolerance 1e-7 absolute on
//! entries of size O(1): 50× the rounding bound, far below any real error. Logs are compared on a
//! common branch (`unwrap_*`), so steps across θ = π are fine and exact π is tested too.

use crate::common::lie::*;
use lieposenet::lie::{quat, se3, so3, Se3};
use nalgebra::{SMatrix, Vector3, Vector4, Vector6};
use proptest::prelude::*;

const H: f64 = 1e-6;
const TOL: f64 = 1e-7;

fn v3(x: &[f64]) -> Vector3<f64> {
    Vector3::new(x[0], x[1], x[2])
}
fn v6(x: &[f64]) -> Vector6<f64> {
    Vector6::from_column_slice(x)
}

/// The largest entry-wise gap between the analytic Jacobian `j` and the central difference of
/// `f` at `x`.
fn fd_err<const R: usize, const C: usize>(
    j: &SMatrix<f64, R, C>,
    x: &[f64],
    f: impl FnMut(&[f64]) -> Vec<f64>,
) -> f64 {
    let fd = fd_jacobian(x, H, f);
    max_err(|r, c| j[(r, c)], &fd)
}

proptest! {
    #![proptest_config(proptest_config(200))]

    /// exp(φ + dφ) ≈ exp(J_l dφ) exp(φ)  and  ≈ exp(φ) exp(J_r dφ).
    #[test]
    fn so3_left_right_jacobian(p in rotvec(angle())) {
        let r0 = so3::exp(&p);
        prop_assert!(fd_err(&so3::left_jacobian(&p), p.as_slice(), |x| so3::log(&(so3::exp(&v3(x)) * r0.transpose())).as_slice().to_vec()) < TOL);
        prop_assert!(fd_err(&so3::right_jacobian(&p), p.as_slice(), |x| so3::log(&(r0.transpose() * so3::exp(&v3(x)))).as_slice().to_vec()) < TOL);
    }

    /// log(exp(ε) R) ≈ log R + J_l⁻¹ ε  and  log(R exp(ε)) ≈ log R + J_r⁻¹ ε.
    #[test]
    fn so3_left_right_jacobian_inv(p in rotvec(angle())) {
        let r = so3::exp(&p);
        let p0 = so3::log(&r);
        prop_assert!(fd_err(&so3::left_jacobian_inv(&p0), &[0.0; 3], |e| unwrap_so3(so3::log(&(so3::exp(&v3(e)) * r)), &p0).as_slice().to_vec()) < TOL, "{p:?}");
        prop_assert!(fd_err(&so3::right_jacobian_inv(&p0), &[0.0; 3], |e| unwrap_so3(so3::log(&(r * so3::exp(&v3(e)))), &p0).as_slice().to_vec()) < TOL);
    }

    /// SE(3): exp(ξ + dξ) ≈ exp(𝒥_l dξ) exp(ξ) ≈ exp(ξ) exp(𝒥_r dξ).
    #[test]
    fn se3_left_right_jacobian(x in xi(angle())) {
        let t0 = Se3::exp(&x);
        let ti = t0.inverse();
        prop_assert!(fd_err(&se3::left_jacobian(&x), x.as_slice(), |y| (Se3::exp(&v6(y)) * ti).log().as_slice().to_vec()) < TOL, "{x:?}");
        prop_assert!(fd_err(&se3::right_jacobian(&x), x.as_slice(), |y| (ti * Se3::exp(&v6(y))).log().as_slice().to_vec()) < TOL);
    }

    /// SE(3): log(exp(ε) T) ≈ log T + 𝒥_l⁻¹ ε, log(T exp(ε)) ≈ log T + 𝒥_r⁻¹ ε.
    #[test]
    fn se3_left_right_jacobian_inv(x in xi(angle())) {
        let t = Se3::exp(&x);
        let x0 = t.log();
        prop_assert!(fd_err(&se3::left_jacobian_inv(&x0), &[0.0; 6], |e| unwrap_se3(&(Se3::exp(&v6(e)) * t), &x0).as_slice().to_vec()) < TOL, "{x:?}");
        prop_assert!(fd_err(&se3::right_jacobian_inv(&x0), &[0.0; 6], |e| unwrap_se3(&(t * Se3::exp(&v6(e))), &x0).as_slice().to_vec()) < TOL);
    }

    /// ∂R/∂q for the raw quaternion (normalisation included), the body tangent D with
    /// R(q + dq) ≈ R exp((D dq)^), and ∂(q/|q|)/∂q. |q| ∈ [0.5, 2], so H/|q| stays ≤ 2e-6.
    #[test]
    fn quat_jacobians(q in raw_quat()) {
        let dr = quat::rotation_jacobian(&q);
        let fd = fd_jacobian(q.as_slice(), H, |x| {
            // Row-major 3×3 flattened.
            let r = quat::raw_to_rotation(&Vector4::from_column_slice(x));
            (0..9).map(|k| r[(k / 3, k % 3)]).collect()
        });
        prop_assert!(max_err(|k, i| dr[i][(k / 3, k % 3)], &fd) < TOL);

        let r0 = quat::raw_to_rotation(&q);
        let d = quat::tangent_jacobian(&q);
        let fd = fd_jacobian(q.as_slice(), H, |x| {
            so3::log(&(r0.transpose() * quat::raw_to_rotation(&Vector4::from_column_slice(x)))).as_slice().to_vec()
        });
        prop_assert!(max_err(|a, b| d[(a, b)], &fd) < TOL);

        let nj = quat::normalize_jacobian(&q);
        let fd = fd_jacobian(q.as_slice(), H, |x| quat::normalize(&Vector4::from_column_slice(x)).q.as_slice().to_vec());
        prop_assert!(max_err(|a, b| nj[(a, b)], &fd) < TOL);
    }

    /// The rotation error of the Lie L1/L2 losses, φ(q) = log(R(q)ᵀ R_gt), has
    /// ∂φ/∂q = −J_l⁻¹(φ)·D, finite and matching FD at every error angle, 1e-7 from the
    /// identity included (where the reference's acos-based gradient was NaN).
    #[test]
    fn rotation_error_jacobian(q in raw_quat(), e in rotvec(angle())) {
        let rg = quat::raw_to_rotation(&q) * so3::exp(&e);
        let phi = |x: &[f64]| so3::log(&(quat::raw_to_rotation(&Vector4::from_column_slice(x)).transpose() * rg));
        let p0 = phi(q.as_slice());
        let j = -(so3::left_jacobian_inv(&p0) * quat::tangent_jacobian(&q));
        prop_assert!(j.iter().all(|v| v.is_finite()));
        let fd = fd_jacobian(q.as_slice(), H, |x| unwrap_so3(phi(x), &p0).as_slice().to_vec());
        prop_assert!(max_err(|a, b| j[(a, b)], &fd) < TOL, "{e:?}");
    }
}
