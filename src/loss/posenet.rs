//! `posenet` (paper eq. 5): `MSE(t̂, t) + β·MSE(q̂/|q̂|, q)`, fixed β.
//!
//! As in the paper's text, the *predicted* quaternion is normalised before the comparison; the
//! target is unit with w ≥ 0 (from its matrix). Means are over batch × components.

use super::common::pose_from_tq;
use super::kind::LossKind;
use super::pose_loss::{LossBatch, LossParam, PoseLoss};
use super::two_term::{quat_residual, two_term, Penalty, Weights};
use crate::pose::Pose;

/// Default β = 500: inside the range Kendall et al. (PoseNet, 2015) report for indoor scenes
/// (120–750), the family 7-Scenes belongs to. Use [`PoseNetLoss::new`] for another value.
pub const DEFAULT_BETA: f64 = 500.0;

#[derive(Clone, Debug)]
pub struct PoseNetLoss {
    beta: f64,
}

impl PoseNetLoss {
    pub fn new(beta: f64) -> Self {
        PoseNetLoss { beta }
    }

    pub fn beta(&self) -> f64 {
        self.beta
    }
}

impl PoseLoss for PoseNetLoss {
    fn kind(&self) -> LossKind {
        LossKind::PoseNet
    }
    /// None: β is a fixed hyper-parameter.
    fn params(&self) -> &[LossParam] {
        &[]
    }
    fn params_mut(&mut self) -> &mut [LossParam] {
        &mut []
    }
    fn batch_value_and_grad(&self, b: LossBatch<'_>) -> f64 {
        let weights = Weights::Fixed { beta: self.beta };
        two_term(LossKind::PoseNet, weights, Penalty::L2, b, quat_residual)
    }
    fn predict(&self, output: &[f32]) -> Pose {
        pose_from_tq(&output[..3], &output[3..7])
    }
}
