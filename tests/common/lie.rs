//! Shared generators and finite-difference helpers for the lie_* and loss_* tests.

use std::f64::consts::PI;

use lieposenet::lie::{quat, so3, Se3};
use nalgebra::{DVector, Vector3, Vector4, Vector6};
use proptest::prelude::*;

/// `cases` cases. A failing case is saved beside the test file
/// (`NAME.proptest-regressions`, proptest's default) and replayed first on every later run:
/// commit it, and the case stays a regression test.
pub fn proptest_config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        ..ProptestConfig::default()
    }
}

/// Rotation angles over the whole range [0, π], weighted towards the edges: uniform on [0, π],
/// within 1e-7 and 1e-4 of 0, exact 0 and π, and within 1e-4 of π.
pub fn angle() -> impl Strategy<Value = f64> {
    prop_oneof![
        5 => 0.0..PI,
        1 => 0.0..1e-7,
        1 => 1e-7..1e-4,
        1 => (PI - 1e-4)..PI,
        1 => Just(0.0),
        1 => Just(PI),
    ]
}

/// Angles for properties that need `|φ| < π` strictly (log's branch is ±π·a at π):
/// the near-π band stops 1e-10 short of π, where rounding could still flip the branch.
pub fn angle_open() -> impl Strategy<Value = f64> {
    angle_short_of_pi(1e-10)
}

/// Error angles for loss finite differences: the loss is not differentiable where the error
/// crosses θ = π (log switches branch), so the near-π band stops 1e-5 short of π, 10× the
/// largest rotation a 1e-6 step in a raw quaternion of norm ≥ 0.5 can make (4e-6).
pub fn angle_fd() -> impl Strategy<Value = f64> {
    angle_short_of_pi(1e-5)
}

/// [`angle`] without π itself: its near-π band stops `gap` short of π.
fn angle_short_of_pi(gap: f64) -> impl Strategy<Value = f64> {
    prop_oneof![
        5 => 0.0..PI,
        1 => 0.0..1e-7,
        1 => 1e-7..1e-4,
        1 => (PI - 1e-4)..(PI - gap),
        1 => Just(0.0),
    ]
}

/// A unit vector (normalised uniform cube sample; near-zero samples replaced by x).
pub fn unit3() -> impl Strategy<Value = Vector3<f64>> {
    prop::array::uniform3(-1.0f64..1.0).prop_map(|a| {
        let v = Vector3::from(a);
        let n = v.norm();
        if n < 1e-3 {
            Vector3::x()
        } else {
            v / n
        }
    })
}

/// A unit vector with every component at least 0.2/√3 in size (for L1 losses, whose kinks sit at
/// zero components).
pub fn unit3_off_axes() -> impl Strategy<Value = Vector3<f64>> {
    (
        prop::array::uniform3(0.2f64..1.0),
        prop::array::uniform3(any::<bool>()),
    )
        .prop_map(|(m, s)| {
            let v = Vector3::from(std::array::from_fn(|i| if s[i] { m[i] } else { -m[i] }));
            v.normalize()
        })
}

pub fn rotvec(a: impl Strategy<Value = f64>) -> impl Strategy<Value = Vector3<f64>> {
    (unit3(), a).prop_map(|(u, t)| u * t)
}

pub fn translation() -> impl Strategy<Value = Vector3<f64>> {
    prop::array::uniform3(-3.0f64..3.0).prop_map(Vector3::from)
}

pub fn xi(a: impl Strategy<Value = f64>) -> impl Strategy<Value = Vector6<f64>> {
    (translation(), rotvec(a)).prop_map(|(r, p)| join(&r, &p))
}

/// A uniformly spread unit quaternion (normalised 4-cube sample).
pub fn unit_quat() -> impl Strategy<Value = Vector4<f64>> {
    prop::array::uniform4(-1.0f64..1.0).prop_map(|a| {
        let v = Vector4::from(a);
        let n = v.norm();
        if n < 1e-3 {
            Vector4::new(1.0, 0.0, 0.0, 0.0)
        } else {
            v / n
        }
    })
}

pub fn join(r: &Vector3<f64>, p: &Vector3<f64>) -> Vector6<f64> {
    Vector6::new(r.x, r.y, r.z, p.x, p.y, p.z)
}

pub fn phi_of(x: &Vector6<f64>) -> Vector3<f64> {
    Vector3::new(x[3], x[4], x[5])
}

/// Of the two logs of a rotation near θ = π (φ and φ − 2π·φ/|φ|), the one nearer `reference`, so
/// finite differences can step across the branch cut.
pub fn unwrap_so3(phi: Vector3<f64>, reference: &Vector3<f64>) -> Vector3<f64> {
    let t = phi.norm();
    if t < 1.0 {
        return phi;
    }
    let alt = phi - phi * (2.0 * PI / t);
    if (alt - reference).norm() < (phi - reference).norm() {
        alt
    } else {
        phi
    }
}

/// SE(3) version of [`unwrap_so3`]: ρ is recomputed with the chosen φ.
pub fn unwrap_se3(t: &Se3<f64>, reference: &Vector6<f64>) -> Vector6<f64> {
    let phi = unwrap_so3(so3::log(&t.r), &phi_of(reference));
    join(&(so3::left_jacobian_inv(&phi) * t.t), &phi)
}

/// Central finite difference of `f: R^n → R^m` at `x`, step `h`; returns the m×n Jacobian
/// column by column.
pub fn fd_jacobian(x: &[f64], h: f64, mut f: impl FnMut(&[f64]) -> Vec<f64>) -> Vec<Vec<f64>> {
    let mut cols = Vec::with_capacity(x.len());
    let mut xp = x.to_vec();
    for i in 0..x.len() {
        xp[i] = x[i] + h;
        let fp = f(&xp);
        xp[i] = x[i] - h;
        let fm = f(&xp);
        xp[i] = x[i];
        cols.push(
            fp.iter()
                .zip(&fm)
                .map(|(a, b)| (a - b) / (2.0 * h))
                .collect(),
        );
    }
    cols
}

/// Max |a − b| over a matrix given as `a(row, col)` and FD columns.
pub fn max_err(a: impl Fn(usize, usize) -> f64, fd: &[Vec<f64>]) -> f64 {
    let mut e = 0.0f64;
    for (c, col) in fd.iter().enumerate() {
        for (r, v) in col.iter().enumerate() {
            e = e.max((a(r, c) - v).abs());
        }
    }
    e
}

pub fn dv(v: &[f64]) -> DVector<f64> {
    DVector::from_column_slice(v)
}

pub fn raw_quat_scale() -> impl Strategy<Value = f64> {
    prop_oneof![0.5f64..2.0, -2.0f64..-0.5]
}

/// A raw network quaternion: a unit quaternion times a scale of either sign.
pub fn raw_quat() -> impl Strategy<Value = Vector4<f64>> {
    (unit_quat(), raw_quat_scale()).prop_map(|(q, s)| q * s)
}

pub fn rot_of_quat(q: &Vector4<f64>) -> nalgebra::Matrix3<f64> {
    quat::raw_to_rotation(q)
}
