//! Our SO(3)/SE(3) against Sophus (via sophuspy), an independent implementation: the fixture is
//! written once by `tests/fixtures/make_lie_fixture.py` and committed.
//!
//! Tolerances: exp 1e-13 on matrix entries (each side rounds to a few ulps); log 1e-11·(1+|ξ|)
//! (Sophus takes θ from its quaternion with atan, we from atan2 on the matrix; near π the two
//! routes differ by ~1e-12 after the matrix → quaternion conversion).
//!
//! One allowance for Sophus itself: its SE(3) exp/log evaluate (1 − cos θ)/θ² and friends in
//! closed form down to θ = 1e-10, which loses about ε/θ² of the coefficient to cancellation, so
//! its translation is off by up to ~4ε·|ρ|/θ (1e-9 at θ = 1e-7). We use the Taylor series there;
//! the tolerance adds that bound and the test checks that the cases needing it are tiny-θ ones.

use lieposenet::lie::{so3, Se3};
use nalgebra::{Matrix3, Matrix4, Vector3, Vector6};
use serde_json::Value;

use crate::common::json_f64s;

fn load() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/lie_reference.json"
    );
    let text = std::fs::read_to_string(path)
        .expect("fixture missing: run tests/fixtures/make_lie_fixture.py");
    serde_json::from_str(&text).expect("fixture is not JSON")
}

fn m3(v: &Value) -> Matrix3<f64> {
    Matrix3::from_row_slice(&json_f64s(v))
}
fn m4(v: &Value) -> Matrix4<f64> {
    Matrix4::from_row_slice(&json_f64s(v))
}

/// Bound on Sophus's cancellation error in the translation part (see the header): 4ε|ρ|/θ.
/// Zero for θ ≥ 1e-3, where it is below the tight tolerance anyway.
fn sophus_cancellation(x: &Vector6<f64>) -> f64 {
    let theta = Vector3::new(x[3], x[4], x[5]).norm();
    let rho = Vector3::new(x[0], x[1], x[2]).norm();
    if (1e-10..1e-3).contains(&theta) {
        4.0 * f64::EPSILON * rho / theta
    } else {
        0.0
    }
}

fn cases<'a>(f: &'a Value, key: &str) -> &'a Vec<Value> {
    let c = f[key].as_array().expect("case list");
    assert!(c.len() >= 50, "{key}: too few cases");
    c
}

#[test]
fn so3_matches_sophus() {
    let f = load();
    for c in cases(&f, "so3_exp") {
        let phi = Vector3::from_column_slice(&json_f64s(&c["phi"]));
        let e = (so3::exp(&phi) - m3(&c["r"])).abs().max();
        assert!(e < 1e-13, "exp {phi:?}: {e}");
    }
    let mut near_pi = 0;
    for c in cases(&f, "so3_log") {
        let want = Vector3::from_column_slice(&json_f64s(&c["phi"]));
        let got = so3::log(&m3(&c["r"]));
        near_pi += usize::from(want.norm() > std::f64::consts::PI - 1e-4);
        let e = (got - want).norm();
        assert!(e < 1e-11 * (1.0 + want.norm()), "log {want:?}: {got:?}");
    }
    assert!(near_pi >= 10, "fixture lacks near-π cases");
}

#[test]
fn se3_matches_sophus() {
    let f = load();
    let mut allowance_used = 0;
    for c in cases(&f, "se3_exp") {
        let x = Vector6::from_column_slice(&json_f64s(&c["xi"]));
        let e = (Se3::exp(&x).matrix() - m4(&c["m"])).abs().max();
        let tight = 1e-13 * (1.0 + x.norm());
        allowance_used += usize::from(e >= tight);
        assert!(e < tight + sophus_cancellation(&x), "exp {x:?}: {e}");
    }
    for c in cases(&f, "se3_log") {
        let want = Vector6::from_column_slice(&json_f64s(&c["xi"]));
        let got = Se3::from_matrix(&m4(&c["m"])).log();
        let e = (got - want).norm();
        let tight = 1e-11 * (1.0 + want.norm());
        allowance_used += usize::from(e >= tight);
        assert!(
            e < tight + sophus_cancellation(&want),
            "log {want:?}: {got:?}"
        );
    }
    // The allowance applies only below θ = 1e-3 (40% of the fixture); 36 of 200 cases use it.
    assert!(
        allowance_used <= 80,
        "{allowance_used} cases outside the tight bound"
    );
    for c in cases(&f, "se3_compose") {
        let a = Se3::from_matrix(&m4(&c["a"]));
        let b = Se3::from_matrix(&m4(&c["b"]));
        assert!(((a * b).matrix() - m4(&c["ab"])).abs().max() < 1e-13 * 10.0);
        assert!((a.inverse().matrix() - m4(&c["a_inv"])).abs().max() < 1e-13 * 10.0);
    }
}
