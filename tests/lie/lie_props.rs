//! Group identities of the Lie geometry on random elements over the whole angle range.

use std::f64::consts::PI;

use crate::common::lie::*;
use lieposenet::lie::{quat, se3, so3, Se3};
use nalgebra::{Matrix3, Matrix4, Matrix6, Vector3, Vector4};
use proptest::prelude::*;

fn cfg() -> ProptestConfig {
    proptest_config(300)
}

fn mat_err4(a: &Matrix4<f64>, b: &Matrix4<f64>) -> f64 {
    (a - b).abs().max()
}

proptest! {
    #![proptest_config(cfg())]

    /// exp(log T) = T, θ = π included (either branch of log is a valid answer there).
    /// Tolerance 1e-12·(1 + |t|): exp and log each cost a few ulps, times |t| ≤ 3√3.
    #[test]
    fn exp_log_is_identity(x in xi(angle())) {
        let t = Se3::exp(&x);
        let back = Se3::exp(&t.log());
        let tol = 1e-12 * (1.0 + t.t.norm());
        prop_assert!(mat_err4(&back.matrix(), &t.matrix()) <= tol, "{x:?}");
    }

    /// log(exp ξ) = ξ for |φ| < π. Tolerance 1e-11·(1 + |ξ|): θ comes back to ~1e-16 even near π
    /// (atan2, axis from the symmetric part); ρ = J_l⁻¹ t is well conditioned on [0, π].
    #[test]
    fn log_exp_is_identity(x in xi(angle_open())) {
        let back = Se3::exp(&x).log();
        prop_assert!((back - x).norm() <= 1e-11 * (1.0 + x.norm()), "{x:?} -> {back:?}");
        let p = phi_of(&x);
        let bp = so3::log(&so3::exp(&p));
        prop_assert!((bp - p).norm() <= 1e-12 * (1.0 + p.norm()), "{p:?} -> {bp:?}");
    }

    /// log(T⁻¹) = −log(T) for |φ| < π; same tolerance as above.
    #[test]
    fn log_of_inverse(x in xi(angle_open())) {
        let t = Se3::exp(&x);
        let a = t.inverse().log();
        let b = t.log();
        prop_assert!((a + b).norm() <= 1e-11 * (1.0 + x.norm()), "{a:?} vs {b:?}");
        let c = t.compose(&t.inverse());
        prop_assert!(mat_err4(&c.matrix(), &Matrix4::identity()) <= 1e-13 * (1.0 + x.norm()));
    }

    /// R(q) is orthonormal with det 1 and R(q) = R(−q), for raw quaternions of any scale,
    /// tiny and huge included (normalisation inside). Tolerance 1e-14: ~10 ulps.
    #[test]
    fn quat_rotation_orthonormal(q in unit_quat(), scale in prop_oneof![1e-30f64..1e-20, 0.5f64..2.0, 1e20f64..1e30]) {
        let raw = q * scale;
        let r = quat::raw_to_rotation(&raw);
        prop_assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-14);
        prop_assert!((r.determinant() - 1.0).abs() < 1e-14);
        let rn = quat::raw_to_rotation(&-raw);
        prop_assert!((r - rn).abs().max() == 0.0);
        // Round trip through the matrix, w ≥ 0.
        let q2 = quat::from_rotation(&r);
        let q1 = if q[0] < 0.0 { -q } else { q };
        prop_assert!(q2[0] >= 0.0);
        // Sign ambiguity only at w = 0 exactly; compare up to sign.
        prop_assert!((q2 - q1).norm().min((q2 + q1).norm()) < 1e-14);
    }

    /// The quaternion and the SO(3) exponential agree: R(exp_pure(φ/2)) = exp(φ), and MapNet's
    /// log is half the rotation vector.
    #[test]
    fn quat_and_so3_agree(p in rotvec(angle_open())) {
        let q = quat::exp_pure(&(p * 0.5));
        prop_assert!((quat::to_rotation(&q) - so3::exp(&p)).abs().max() < 1e-14);
        prop_assert!((quat::log_unit(&q) * 2.0 - p).norm() < 1e-14 * (1.0 + p.norm()));
    }

    /// Adjoint: T exp(ξ) T⁻¹ = exp(Ad_T ξ). Tolerance 1e-11·(1 + |t|)²: Ad scales ρ by up to |t|.
    #[test]
    fn adjoint_conjugates(a in xi(angle()), x in xi(angle())) {
        let t = Se3::exp(&a);
        let lhs = t.compose(&Se3::exp(&x)).compose(&t.inverse());
        let rhs = Se3::exp(&(t.adjoint() * x));
        let s = 1.0 + t.t.norm();
        prop_assert!(mat_err4(&lhs.matrix(), &rhs.matrix()) <= 1e-11 * s * s);
    }

    /// J_l J_l⁻¹ = I on SO(3) and SE(3), at every θ ∈ [0, π]. Tolerance 1e-13·(1+|ρ|)².
    #[test]
    fn jacobian_inverses(x in xi(angle())) {
        let p = phi_of(&x);
        let e = (so3::left_jacobian(&p) * so3::left_jacobian_inv(&p) - Matrix3::identity()).abs().max();
        prop_assert!(e < 1e-13);
        let e = (so3::right_jacobian(&p) * so3::right_jacobian_inv(&p) - Matrix3::identity()).abs().max();
        prop_assert!(e < 1e-13);
        let s = 1.0 + x.norm();
        let e = (se3::left_jacobian(&x) * se3::left_jacobian_inv(&x) - Matrix6::identity()).abs().max();
        prop_assert!(e < 1e-13 * s * s);
        let e = (se3::right_jacobian(&x) * se3::right_jacobian_inv(&x) - Matrix6::identity()).abs().max();
        prop_assert!(e < 1e-13 * s * s);
        prop_assert!(se3::left_jacobian_inv(&x).iter().all(|v| v.is_finite()));
    }

    /// f32 keeps f32 accuracy over the whole range, π's neighbourhood included (the reference's
    /// library blew up there). The f64 result on the same (f32) input is the oracle; tolerance
    /// 4e-6 on φ (≈ 30 f32 ulps of π) and 1e-6 on R.
    #[test]
    fn f32_accuracy(p in rotvec(angle_open())) {
        let p32: Vector3<f32> = p.map(|v| v as f32);
        let r32 = so3::exp(&p32);
        let r64 = so3::exp(&p32.map(f64::from));
        prop_assert!((r32.map(f64::from) - r64).abs().max() < 1e-6);
        let l32 = so3::log(&r32).map(f64::from);
        let l64 = so3::log(&r32.map(f64::from));
        // Near π the two may pick opposite branches for the same f32 matrix.
        let l32 = unwrap_so3(l32, &l64);
        prop_assert!((l32 - l64).norm() < 4e-6, "{p:?}: {l32:?} vs {l64:?}");
        // SE(3) log in f32: ρ = J_l⁻¹ t inherits φ's error times |t| ≤ 3√3.
        let t32 = Vector3::new(1.5f32, -2.0, 0.7);
        let x32 = Se3::new(r32, t32).log().map(f64::from);
        let x64 = Se3::new(r32.map(f64::from), t32.map(f64::from)).log();
        if (phi_of(&x32) - phi_of(&x64)).norm() < 1.0 {
            prop_assert!((x32 - x64).norm() < 3e-5, "{x32:?} vs {x64:?}");
        }
        let j32 = so3::left_jacobian_inv(&p32).map(f64::from);
        let j64 = so3::left_jacobian_inv(&p32.map(f64::from));
        prop_assert!((j32 - j64).abs().max() < 1e-6);
    }
}

/// Edge cases written out: identity, exact π about each axis, a 1e-300 rotation, garbage input.
#[test]
fn log_edge_cases() {
    assert_eq!(so3::log(&Matrix3::<f64>::identity()), Vector3::zeros());
    for axis in [
        Vector3::x(),
        Vector3::y(),
        Vector3::z(),
        Vector3::new(1.0, 1.0, 1.0).normalize(),
    ] {
        let r = so3::exp(&(axis * PI));
        let p = so3::log(&r);
        assert!((p.norm() - PI).abs() < 1e-15);
        assert!((p.normalize().dot(&axis).abs() - 1.0).abs() < 1e-15);
        let x = Se3::new(r, Vector3::new(1.0, 2.0, 3.0)).log();
        assert!(x.iter().all(|v| v.is_finite()));
    }
    let tiny = Vector3::new(1e-300, -2e-300, 3e-300);
    assert_eq!(so3::log(&so3::exp(&tiny)), tiny);
    // Not a rotation: must not panic; result finite for finite input.
    let junk = Matrix3::<f64>::new(-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    assert!(so3::log(&junk).iter().all(|v| v.is_finite()));
    let zero = Matrix3::<f64>::zeros();
    assert!(so3::log(&zero).iter().all(|v| v.is_finite()));
    // Raw quaternion q = 0: identity rotation, finite derivatives.
    let q0 = Vector4::<f64>::zeros();
    assert_eq!(quat::raw_to_rotation(&q0), Matrix3::identity());
    assert!(quat::tangent_jacobian(&q0).iter().all(|v| v.is_finite()));
}

proptest! {
    #![proptest_config(proptest_config(300))]

    /// The metric's rotation error is the angle of the relative rotation, |log(R_aᵀ R_b)|, over
    /// the whole range (1e-7 rad included). Tolerance 1e-12° + 1e-12 relative.
    #[test]
    fn rotation_error_is_log_angle(qa in unit_quat(), e in rotvec(angle_open())) {
        use lieposenet::metrics::rotation_error_deg;
        let ra = quat::to_rotation(&qa);
        let a = Se3::new(ra, Vector3::zeros()).to_pose();
        let b = Se3::new(ra * so3::exp(&e), Vector3::zeros()).to_pose();
        let want = e.norm().to_degrees();
        let got = rotation_error_deg(&a, &b);
        prop_assert!((got - want).abs() <= 1e-12 + 1e-12 * want, "{got} vs {want}");
    }

    /// log of an arbitrary finite matrix (not a rotation) returns a finite vector, never panics;
    /// the same check the `se3_log` fuzz target makes on raw bytes.
    #[test]
    fn log_of_any_matrix_is_finite(m in prop::array::uniform9(-1e6f64..1e6)) {
        let m = Matrix3::from_row_slice(&m);
        prop_assert!(so3::log(&m).iter().all(|v| v.is_finite()));
        let x = Se3::new(m, Vector3::new(1.0, 2.0, 3.0)).log();
        prop_assert!(x.iter().all(|v| v.is_finite()));
    }
}
