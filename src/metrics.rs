//! Pose error metrics: translation error (m), rotation angle error (°), median.

use crate::data::sample::Sample;
use crate::pose::Pose;
use std::collections::BTreeMap;

/// `‖t₁ − t₂‖` in metres.
pub fn translation_error(a: &Pose, b: &Pose) -> f64 {
    let d: f64 = (0..3).map(|i| (a.t[i] - b.t[i]).powi(2)).sum();
    d.sqrt()
}

/// Rotation angle between two poses in degrees, `2·acos|q₁·q₂|` in exact arithmetic, computed as
/// `2·atan2(|vec(q₁* ⊗ q₂)|, |w(q₁* ⊗ q₂)|)`, which keeps full accuracy for tiny angles (where
/// `acos` of a number near 1 loses half the digits) and does not need unit inputs (both
/// arguments of atan2 scale alike). Range [0°, 180°].
pub fn rotation_error_deg(a: &Pose, b: &Pose) -> f64 {
    let [aw, ax, ay, az] = a.q;
    let [bw, bx, by, bz] = b.q;
    // conj(a) ⊗ b
    let w = aw * bw + ax * bx + ay * by + az * bz;
    let x = aw * bx - ax * bw - (ay * bz - az * by);
    let y = aw * by - ay * bw - (az * bx - ax * bz);
    let z = aw * bz - az * bw - (ax * by - ay * bx);
    let v = (x * x + y * y + z * z).sqrt();
    (2.0 * v.atan2(w.abs())).to_degrees()
}

/// Median (the mean of the two middle values for an even count); NaN for an empty set. Sorts the
/// slice in place (NaNs, if any, sort last).
pub fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    values.sort_by(|a, b| a.total_cmp(b));
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// Per scene: (median translation error in m, median rotation error in °).
pub type SceneErrors = BTreeMap<String, (f64, f64)>;

/// Median errors of `predictions` against the samples' poses, overall and per scene.
pub fn median_errors(samples: &[Sample], predictions: &[Pose]) -> (f64, f64, SceneErrors) {
    let mut by_scene: BTreeMap<String, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    let (mut ts, mut rs) = (Vec::new(), Vec::new());
    for (s, p) in samples.iter().zip(predictions) {
        let te = translation_error(p, &s.pose);
        let re = rotation_error_deg(p, &s.pose);
        ts.push(te);
        rs.push(re);
        let e = by_scene.entry(s.scene.clone()).or_default();
        e.0.push(te);
        e.1.push(re);
    }
    let scenes = by_scene
        .into_iter()
        .map(|(k, (mut t, mut r))| (k, (median(&mut t), median(&mut r))))
        .collect();
    (median(&mut ts), median(&mut rs), scenes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn turn(axis: [f64; 3], deg: f64) -> Pose {
        let h = deg.to_radians() / 2.0;
        let n = (axis[0].powi(2) + axis[1].powi(2) + axis[2].powi(2)).sqrt();
        Pose {
            t: [0.0; 3],
            q: [
                h.cos(),
                h.sin() * axis[0] / n,
                h.sin() * axis[1] / n,
                h.sin() * axis[2] / n,
            ],
        }
    }

    #[test]
    fn rotation_error_known_angles() {
        for deg in [1e-9, 1e-6, 1e-3, 0.5, 10.0, 90.0, 179.0, 180.0] {
            // Against the identity the product is exact, so even 1e-9° comes back to a few ulps
            // (2·acos(cos(h)) would give 0 below ~1e-6°).
            let id = Pose::IDENTITY;
            let got = rotation_error_deg(&id, &turn([0.3, -0.5, 0.8], deg));
            assert!((got - deg).abs() <= 1e-14 * deg, "{deg}: {got}");
            // Between two arbitrary poses the inputs' own rounding (~1e-16 rad) bounds the
            // result: 1e-12° absolute below 1°, 1e-12 relative above.
            let a = turn([0.3, -0.5, 0.8], 37.0);
            // Same axis, so the angles add: the relative angle is `deg`.
            let b = turn([0.3, -0.5, 0.8], 37.0 + deg);
            let got = rotation_error_deg(&a, &b);
            assert!((got - deg).abs() <= 1e-12 * deg.max(1.0), "{deg}: {got}");
            // Sign of either quaternion does not matter.
            let nb = Pose {
                t: b.t,
                q: b.q.map(|v| -v),
            };
            assert!((rotation_error_deg(&a, &nb) - got).abs() < 1e-12);
        }
        // The 2·acos form the paper states, where it is well conditioned.
        let a = turn([1.0, 2.0, 3.0], 20.0);
        let b = turn([-1.0, 0.5, 0.2], 75.0);
        let dot: f64 = (0..4).map(|i| a.q[i] * b.q[i]).sum();
        let want = (2.0 * dot.abs().acos()).to_degrees();
        assert!((rotation_error_deg(&a, &b) - want).abs() < 1e-10);
    }

    #[test]
    fn translation_and_median() {
        let a = Pose {
            t: [1.0, 2.0, 3.0],
            q: [1.0, 0.0, 0.0, 0.0],
        };
        let b = Pose {
            t: [4.0, 6.0, 3.0],
            q: [1.0, 0.0, 0.0, 0.0],
        };
        assert_eq!(translation_error(&a, &b), 5.0);
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 2.5);
        assert!(median(&mut []).is_nan());
    }
}
