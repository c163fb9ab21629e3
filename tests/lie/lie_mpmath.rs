//! SO(3)/SE(3) exp, log and the left/right Jacobians with their inverses, and the `lie-full`
//! loss value (correlations and rotation errors from 0 to near π), against 50-digit references
//! computed by `tests/fixtures/make_lie_mpmath.py` from the definitions (matrix exponential,
//! the Jacobians' power series, the loss's formula in docs/reference.md) and committed.
//!
//! Inputs are f64 values stored exactly, so every reference is the exact answer for what our
//! code is given, rounded once; the only other input rounding is the log's, which receives the
//! f64-rounded group element of a 50-digit tangent. Tolerances, per quantity (entries measured
//! against max(1, the matrix's largest entry)); measured worst errors in [`TOL`]'s docs.

use lieposenet::lie::{quat, se3, so3, Se3};
use lieposenet::loss::{self, LossBatch};
use lieposenet::Pose;
use nalgebra::{Matrix3, Matrix4, Vector3, Vector4, Vector6};
use serde_json::Value;

fn load() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/lie_mpmath.json"
    );
    let text = std::fs::read_to_string(path)
        .expect("fixture missing: run tests/fixtures/make_lie_mpmath.py");
    serde_json::from_str(&text).expect("fixture is not JSON")
}

/// The decimal strings of a JSON array, each rounded once to f64.
fn nums(v: &Value) -> Vec<f64> {
    let a = v.as_array().unwrap_or_else(|| panic!("not an array: {v}"));
    a.iter()
        .map(|x| {
            let s = x.as_str().unwrap_or_else(|| panic!("not a string: {x}"));
            s.parse().unwrap_or_else(|_| panic!("not a number: {s}"))
        })
        .collect()
}

/// Largest entry error of `got` (row-major `want`), relative to max(1, largest |want|).
fn rel(got: impl Iterator<Item = f64>, want: &[f64]) -> f64 {
    let scale = want.iter().fold(1.0f64, |m, w| m.max(w.abs()));
    let gap = got.zip(want).fold(0.0f64, |m, (g, w)| m.max((g - w).abs()));
    gap / scale
}

/// Row-major entries of any nalgebra matrix.
fn entries<R: nalgebra::Dim, C: nalgebra::Dim, S: nalgebra::RawStorage<f64, R, C>>(
    m: &nalgebra::Matrix<f64, R, C, S>,
) -> Vec<f64> {
    let (r, c) = m.shape();
    (0..r * c).map(|k| m[(k / c, k % c)]).collect()
}

/// Worst error seen per quantity, printed with --nocapture and held to its tolerance.
struct Worst(Vec<(&'static str, f64, f64)>);

impl Worst {
    fn see(&mut self, what: &'static str, err: f64, tol: f64, case: &str) {
        assert!(err <= tol, "{what} at {case}: error {err:.3e} > {tol:.1e}");
        match self.0.iter_mut().find(|w| w.0 == what) {
            Some(w) => w.1 = w.1.max(err),
            None => self.0.push((what, err, tol)),
        }
    }
    fn print(&self) {
        for (what, err, tol) in &self.0 {
            println!("{what}: worst {err:.2e} (tolerance {tol:.0e})");
        }
    }
}

/// Tolerances (relative, see [`rel`]; each test prints its worst errors).
///
/// Measured (x86-64, 2026-12-24): exp 3.3e-16 (SO(3)) / 5.6e-16 (SE(3)); Jacobians and their
/// inverses 2.2e-16 / 5.5e-16; logs 3.1e-16 / 3.4e-16, δ 3.9e-16; lie-full 7.7e-15. Each is a
/// few ε: every quantity here is well conditioned on 0 ≤ θ < π (the Jacobians' coefficients
/// and the log's axis are smooth there; the log's input rounding of ε/2 per entry moves φ by
/// at most ~ε·|J_r⁻¹| ≤ ε·π/2 and ρ by ~ε·|t|), so the tolerance is ~20× the worst, room for
/// another libm's last-bit sin/cos, yet far below a sign or term error, which moves entries by
/// the term's own size (O(θ) or O(θ²), 0.1–3 on most cases). The loss is `½|Uδ|² + ½Σlv`,
/// values up to ~10³ here, with U amplifying δ's rounding: measured 7.7e-15; tolerance 1e-13.
mod tol {
    pub const EXP: f64 = 1e-14;
    pub const JAC: f64 = 1e-14;
    pub const LOG: f64 = 1e-14;
    pub const LOSS: f64 = 1e-13;
}

#[test]
fn so3_against_mpmath() {
    let f = load();
    let mut w = Worst(Vec::new());
    let cases = f["so3"].as_array().unwrap();
    assert!(cases.len() >= 20);
    for c in cases {
        let p = Vector3::from_column_slice(&nums(&c["phi"]));
        let id = format!("φ = {p:?}");
        let r = nums(&c["exp"]);
        w.see(
            "SO(3) exp",
            rel(entries(&so3::exp(&p)).into_iter(), &r),
            tol::EXP,
            &id,
        );
        for (what, got, key) in [
            ("SO(3) J_l", so3::left_jacobian(&p), "jl"),
            ("SO(3) J_r", so3::right_jacobian(&p), "jr"),
            ("SO(3) J_l⁻¹", so3::left_jacobian_inv(&p), "jl_inv"),
            ("SO(3) J_r⁻¹", so3::right_jacobian_inv(&p), "jr_inv"),
        ] {
            let e = rel(entries(&got).into_iter(), &nums(&c[key]));
            w.see(what, e, tol::JAC, &id);
        }
        // log of the f64-rounded exp(φ): the reference is φ itself.
        let got = so3::log(&Matrix3::from_row_slice(&r));
        w.see(
            "SO(3) log",
            rel(got.iter().copied(), p.as_slice()),
            tol::LOG,
            &id,
        );
    }
    w.print();
}

#[test]
fn se3_against_mpmath() {
    let f = load();
    let mut w = Worst(Vec::new());
    let cases = f["se3"].as_array().unwrap();
    assert!(cases.len() >= 20);
    for c in cases {
        let x = Vector6::from_column_slice(&nums(&c["xi"]));
        let id = format!("ξ = {x:?}");
        let m = nums(&c["exp"]);
        let got = Se3::exp(&x).matrix();
        w.see(
            "SE(3) exp",
            rel(entries(&got).into_iter(), &m),
            tol::EXP,
            &id,
        );
        for (what, got, key) in [
            ("SE(3) J_l", se3::left_jacobian(&x), "jl"),
            ("SE(3) J_r", se3::right_jacobian(&x), "jr"),
            ("SE(3) J_l⁻¹", se3::left_jacobian_inv(&x), "jl_inv"),
            ("SE(3) J_r⁻¹", se3::right_jacobian_inv(&x), "jr_inv"),
        ] {
            let e = rel(entries(&got).into_iter(), &nums(&c[key]));
            w.see(what, e, tol::JAC, &id);
        }
        let got = Se3::from_matrix(&Matrix4::from_row_slice(&m)).log();
        w.see(
            "SE(3) log",
            rel(got.iter().copied(), x.as_slice()),
            tol::LOG,
            &id,
        );
    }
    w.print();
}

/// One image's inputs: outputs (28), floor, target.
fn loss_case(c: &Value) -> (Vec<f64>, Vec<f64>, Pose) {
    let t = nums(&c["target_t"]);
    let q = nums(&c["target_q"]);
    let target = Pose {
        t: [t[0], t[1], t[2]],
        q: [q[0], q[1], q[2], q[3]],
    };
    (nums(&c["outputs"]), nums(&c["base"]), target)
}

/// `lie-full`'s batch value over `outs` (B·28) under one floor.
fn lie_full(outs: &[f64], base: &[f64], targets: &[Pose]) -> f64 {
    let l = loss::build("lie-full").unwrap();
    let mut d_out = vec![0.0; outs.len()];
    let mut d_params = vec![vec![0.0; 6]];
    l.batch_value_and_grad(LossBatch {
        outputs: outs,
        params: &[base.to_vec()],
        targets,
        d_out: &mut d_out,
        d_params: &mut d_params,
    })
}

#[test]
fn lie_full_value_against_mpmath() {
    let f = load();
    let mut w = Worst(Vec::new());
    let cases = f["lie_full"].as_array().unwrap();
    let mut near_pi = 0;
    for c in cases {
        let (out, base, target) = loss_case(c);
        let id = format!("outputs {out:?}");
        let want: f64 = c["value"].as_str().unwrap().parse().unwrap();
        let got = lie_full(&out, &base, &[target]);
        w.see(
            "lie-full value",
            (got - want).abs() / want.abs().max(1.0),
            tol::LOSS,
            &id,
        );
        // δ = log(μ⁻¹ X) on our own geometry, the loss's first step.
        let mu = Se3::from_quat(
            &quat::normalize(&Vector4::from_column_slice(&out[3..7])).q,
            Vector3::from_column_slice(&out[..3]),
        );
        let xg = Se3::from_pose(&target);
        let delta = (mu.inverse() * xg).log();
        let want_d = nums(&c["delta"]);
        w.see(
            "lie-full δ",
            rel(delta.iter().copied(), &want_d),
            tol::LOG,
            &id,
        );
        near_pi += usize::from(
            Vector3::new(want_d[3], want_d[4], want_d[5]).norm() > std::f64::consts::PI - 1e-2,
        );
    }
    assert!(near_pi >= 2, "fixture lacks near-π rotation errors");
    w.print();
}
