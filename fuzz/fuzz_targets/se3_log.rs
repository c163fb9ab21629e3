//! SE(3)/SO(3) log on arbitrary input: never panics; on any real rigid transform (unit
//! quaternion from arbitrary floats, any finite translation) it is finite, |φ| ≤ π, its
//! Jacobian is finite, and exp(log T) = T.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lieposenet::lie::{quat, se3, so3, Se3};
use nalgebra::{Matrix3, Vector3, Vector4};

fn floats(data: &[u8]) -> Vec<f64> {
    data.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

fuzz_target!(|data: &[u8]| {
    let v = floats(data);
    if v.len() < 9 {
        return;
    }
    // 1. Any 3×3 matrix at all: log must return, finite for finite input.
    let m = Matrix3::from_row_slice(&v[..9]);
    let phi = so3::log(&m);
    if m.iter().all(|x| x.is_finite()) && m.abs().max() < 1e150 {
        assert!(phi.iter().all(|x| x.is_finite()), "{m:?} -> {phi:?}");
    }
    // 2. A genuine rigid transform.
    if v.len() < 16 {
        return;
    }
    let q = Vector4::new(v[9], v[10], v[11], v[12]);
    let t = Vector3::new(v[13], v[14], v[15]);
    let n = q.norm();
    if !(n.is_finite() && n > 1e-150 && n < 1e150)
        || !t.iter().all(|x| x.is_finite() && x.abs() < 1e6)
    {
        return;
    }
    let tr = Se3::from_quat(&quat::normalize(&q).q, t);
    let xi = tr.log();
    assert!(xi.iter().all(|x| x.is_finite()), "{tr:?} -> {xi:?}");
    let phi = Vector3::new(xi[3], xi[4], xi[5]);
    assert!(
        phi.norm() <= std::f64::consts::PI * (1.0 + 1e-15),
        "{phi:?}"
    );
    assert!(se3::left_jacobian_inv(&xi).iter().all(|x| x.is_finite()));
    let back = Se3::exp(&xi);
    let err = (back.matrix() - tr.matrix()).abs().max();
    assert!(err <= 1e-12 * (1.0 + t.norm()), "exp(log T) off by {err}");
});
