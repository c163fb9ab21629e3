//! One scored test frame: δ, Σ and the pose errors.

use crate::lie::Se3;
use crate::metrics;
use crate::pose::Pose;
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// What the uncertainty metrics need of one test frame.
#[derive(Clone, Debug)]
pub struct Frame {
    pub scene: String,
    /// `δ = log_SE3(μ⁻¹X)`, `[ρ, φ]`.
    pub delta: Vector6<f64>,
    /// Predicted Σ, `[ρ, φ]` order.
    pub sigma: Matrix6<f64>,
    /// Translation error, m.
    pub t_err: f64,
    /// Rotation error, degrees.
    pub r_err: f64,
    /// The predicted pose μ (the neighbour term of `FeatureNovelty` measures from it).
    pub pred: Pose,
}

impl Frame {
    /// From the predicted pose, its covariance and the ground truth.
    pub fn new(scene: &str, pred: &Pose, sigma: &[[f64; 6]; 6], truth: &Pose) -> Frame {
        let delta = (Se3::from_pose(pred).inverse() * Se3::from_pose(truth)).log();
        Frame {
            scene: scene.to_string(),
            delta,
            sigma: Matrix6::from_fn(|i, j| sigma[i][j]),
            t_err: metrics::translation_error(pred, truth),
            r_err: metrics::rotation_error_deg(pred, truth),
            pred: *pred,
        }
    }

    /// `(d²₆, d²_ρ, d²_φ)`: Mahalanobis distances of δ, its ρ part and its φ part.
    pub fn mahalanobis(&self) -> (f64, f64, f64) {
        (
            quad_inv(&self.sigma, &self.delta),
            quad_inv3(
                &self.sigma.fixed_view::<3, 3>(0, 0).into(),
                &self.delta.fixed_rows::<3>(0).into(),
            ),
            quad_inv3(
                &self.sigma.fixed_view::<3, 3>(3, 3).into(),
                &self.delta.fixed_rows::<3>(3).into(),
            ),
        )
    }

    /// 1σ spread of translation (m) and rotation (rad): `√tr Σ_ρρ`, `√tr Σ_φφ`.
    pub fn spread(&self) -> (f64, f64) {
        let s = &self.sigma;
        (
            (s[(0, 0)] + s[(1, 1)] + s[(2, 2)]).sqrt(),
            (s[(3, 3)] + s[(4, 4)] + s[(5, 5)]).sqrt(),
        )
    }
}

/// `xᵀΣ⁻¹x` by Cholesky; +∞ when Σ is not positive definite.
fn quad_inv(s: &Matrix6<f64>, x: &Vector6<f64>) -> f64 {
    match s.cholesky() {
        Some(c) => x.dot(&c.solve(x)),
        None => f64::INFINITY,
    }
}

fn quad_inv3(s: &Matrix3<f64>, x: &Vector3<f64>) -> f64 {
    match s.cholesky() {
        Some(c) => x.dot(&c.solve(x)),
        None => f64::INFINITY,
    }
}
