//! SE(3) log on arbitrary rigid transforms: finite, |φ| ≤ π, and exp(log T) gives T back.
#![no_main]
use libfuzzer_sys::fuzz_target;
use lieposenet::lie::Se3;
use nalgebra::{Vector3, Vector4};

fuzz_target!(|v: [f64; 7]| {
    if v.iter().any(|x| !x.is_finite() || x.abs() > 1e6) {
        return;
    }
    let q = Vector4::new(v[0], v[1], v[2], v[3]);
    if q.norm() < 1e-6 {
        return;
    }
    let t = Se3::from_quat(&(q / q.norm()), Vector3::new(v[4], v[5], v[6]));
    let xi = t.log();
    assert!(xi.iter().all(|x| x.is_finite()), "non-finite log {xi:?}");
    let phi = Vector3::new(xi[3], xi[4], xi[5]);
    assert!(phi.norm() <= std::f64::consts::PI + 1e-9);
    let back = Se3::exp(&xi);
    let scale = 1.0 + v[4].abs() + v[5].abs() + v[6].abs();
    assert!((back.matrix() - t.matrix()).abs().max() < 1e-8 * scale);
});
