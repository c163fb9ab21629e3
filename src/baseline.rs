//! What a result must beat, and how hard a split is.
//!
//! * The constant predictor: every test frame of a scene gets that scene's mean training pose —
//!   the mean training translation, and the chordal L2 mean of the training quaternions (the unit
//!   quaternion maximising `Σ (q·qᵢ)²`, i.e. the eigenvector of `Σ qᵢqᵢᵀ` with the largest
//!   eigenvalue; the sign of each `qᵢ` does not matter). A network whose median errors are no
//!   better than this has learned nothing about the images.
//! * Coverage: the share of test frames that have some training frame of the same scene within
//!   a distance and an angle (0.25 m and 10° by default, [`NEAR_M`], [`NEAR_DEG`]).

use crate::data::sample::Sample;
use crate::metrics::{median_errors, SceneErrors};
use crate::metrics::{rotation_error_deg, translation_error};
use crate::pose::Pose;
use nalgebra::{Matrix4, SymmetricEigen};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Distance for "near a training frame", metres.
pub const NEAR_M: f64 = 0.25;
/// Angle for "near a training frame", degrees.
pub const NEAR_DEG: f64 = 10.0;

/// The mean pose: mean translation and chordal L2 mean rotation. Identity for no poses.
pub(crate) fn mean_pose(poses: &[Pose]) -> Pose {
    if poses.is_empty() {
        return Pose::IDENTITY;
    }
    let n = poses.len() as f64;
    let mut t = [0.0; 3];
    let mut m = Matrix4::<f64>::zeros();
    for p in poses {
        for (ti, pi) in t.iter_mut().zip(p.t) {
            *ti += pi / n;
        }
        let q = nalgebra::Vector4::from(p.q);
        m += q * q.transpose();
    }
    let eig = SymmetricEigen::new(m);
    let k = eig.eigenvalues.imax();
    let v = eig.eigenvectors.column(k);
    let norm = v.norm();
    let mut q = [v[0] / norm, v[1] / norm, v[2] / norm, v[3] / norm];
    if q[0] < 0.0 {
        q = q.map(|x| -x);
    }
    Pose { t, q }
}

/// Per scene, the mean pose of its training samples.
pub(crate) fn mean_poses_by_scene(train: &[Sample]) -> BTreeMap<String, Pose> {
    let mut by: BTreeMap<String, Vec<Pose>> = BTreeMap::new();
    for s in train {
        by.entry(s.scene.clone()).or_default().push(s.pose);
    }
    by.into_iter().map(|(k, v)| (k, mean_pose(&v))).collect()
}

/// The constant predictor's median errors on `test` (overall, and per scene), each scene
/// predicted by the mean pose of its own training samples.
pub(crate) fn constant_errors(train: &[Sample], test: &[Sample]) -> (f64, f64, SceneErrors) {
    let means = mean_poses_by_scene(train);
    let preds: Vec<Pose> = test
        .iter()
        .map(|s| means.get(&s.scene).copied().unwrap_or(Pose::IDENTITY))
        .collect();
    median_errors(test, &preds)
}

/// Share (0–1) of `test` samples with a training sample of the same scene within `max_m`
/// metres and `max_deg` degrees. 0 for an empty test set.
pub fn share_near(train: &[Sample], test: &[Sample], max_m: f64, max_deg: f64) -> f64 {
    if test.is_empty() {
        return 0.0;
    }
    let near = test
        .iter()
        .filter(|t| {
            train.iter().any(|r| {
                r.scene == t.scene
                    && translation_error(&r.pose, &t.pose) <= max_m
                    && rotation_error_deg(&r.pose, &t.pose) <= max_deg
            })
        })
        .count();
    near as f64 / test.len() as f64
}

/// Each test sample's distance to its nearest training sample of the same scene, in units of
/// the constant predictor's median errors on that scene (`scale`: scene → (m, °)):
/// `min ‖Δt‖ / c_t + angle / c_r`. A reference for uncertainty rankings: how far a frame lies from
/// what was trained on predicts much of its error, but only the true pose gives it, so no image
/// predictor can use it. NaN for a test sample whose scene has no training sample or scale.
pub fn novelty(train: &[Sample], test: &[Sample], scale: &SceneErrors) -> Vec<f64> {
    test.iter()
        .map(|t| {
            let Some(&(ct, cr)) = scale.get(&t.scene) else {
                return f64::NAN;
            };
            if !(ct > 0.0 && cr > 0.0) {
                return f64::NAN;
            }
            train
                .iter()
                .filter(|r| r.scene == t.scene)
                .map(|r| {
                    translation_error(&r.pose, &t.pose) / ct
                        + rotation_error_deg(&r.pose, &t.pose) / cr
                })
                .fold(f64::NAN, f64::min)
        })
        .collect()
}

/// The constant predictor's result and the split's coverage, as stored beside a run's metrics.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Baseline {
    /// Constant predictor: median translation error (m) over the test split.
    pub median_t_m: f64,
    /// Constant predictor: median rotation error (°) over the test split.
    pub median_r_deg: f64,
    /// Per scene: the constant predictor's (median m, median °).
    pub scenes: SceneErrors,
    /// Share of test frames within [`NEAR_M`] and [`NEAR_DEG`] of a training frame.
    pub share_near: f64,
}

impl Baseline {
    pub fn of(train: &[Sample], test: &[Sample]) -> Baseline {
        let (median_t_m, median_r_deg, scenes) = constant_errors(train, test);
        Baseline {
            median_t_m,
            median_r_deg,
            scenes,
            share_near: share_near(train, test, NEAR_M, NEAR_DEG),
        }
    }

    /// Whether errors `(t, r)` beat the constant predictor in both translation and rotation.
    pub fn beaten_by(&self, t: f64, r: f64) -> bool {
        t < self.median_t_m && r < self.median_r_deg
    }

    /// `""` if `(t, r)` beats the constant in both, else a warning naming what did not.
    pub fn flag(&self, t: f64, r: f64) -> &'static str {
        match (t < self.median_t_m, r < self.median_r_deg) {
            (true, true) => "",
            (false, true) => "  [translation no better than the constant predictor]",
            (true, false) => "  [rotation no better than the constant predictor]",
            (false, false) => "  [NO BETTER THAN THE CONSTANT PREDICTOR]",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yaw(deg: f64, t: [f64; 3]) -> Pose {
        let h = deg.to_radians() / 2.0;
        Pose {
            t,
            q: [h.cos(), 0.0, 0.0, h.sin()],
        }
    }

    #[test]
    fn mean_pose_of_symmetric_yaws_is_the_middle() {
        // ±30° about z around 10°, given with both quaternion signs: the mean is 10°.
        let mut a = yaw(40.0, [1.0, 0.0, 0.0]);
        a.q = a.q.map(|v| -v);
        let b = yaw(-20.0, [3.0, 2.0, 0.0]);
        let m = mean_pose(&[a, b]);
        assert_eq!(m.t, [2.0, 1.0, 0.0]);
        assert!(rotation_error_deg(&m, &yaw(10.0, [0.0; 3])) < 1e-9, "{m:?}");
        assert!(m.q[0] > 0.0);
    }

    fn sample(scene: &str, p: Pose) -> Sample {
        Sample {
            image: "x.png".into(),
            pose: p,
            scene: scene.into(),
            seq: 1,
            frame: 0,
        }
    }

    #[test]
    fn constant_errors_and_coverage() {
        let train = vec![
            sample("a", yaw(0.0, [0.0, 0.0, 0.0])),
            sample("a", yaw(20.0, [1.0, 0.0, 0.0])),
            sample("b", yaw(90.0, [10.0, 0.0, 0.0])),
        ];
        // Scene a's mean is 10° at x = 0.5; b's is itself.
        let test = vec![
            sample("a", yaw(10.0, [0.5, 1.0, 0.0])), // 1 m, 0° from a's mean
            sample("b", yaw(100.0, [10.0, 0.0, 0.0])), // 0 m, 10° from b's mean
        ];
        let (_, _, per) = constant_errors(&train, &test);
        assert!((per["a"].0 - 1.0).abs() < 1e-12 && per["a"].1 < 1e-6);
        assert!(per["b"].0 < 1e-12 && (per["b"].1 - 10.0).abs() < 1e-6);
        // The first test frame is 1.1 m from the nearest training frame; the second is 10° from
        // b's only frame (and b's, not a's, counts).
        assert_eq!(share_near(&train, &test, 0.25, 10.0 + 1e-9), 0.5);
        assert_eq!(share_near(&train, &test, 0.25, 9.0), 0.0);
        let bl = Baseline::of(&train, &test);
        assert!(bl.beaten_by(0.1, 1.0) && !bl.beaten_by(0.1, 100.0));
        assert!(bl.flag(100.0, 100.0).contains("NO BETTER"));
    }
}
