//! `posenet` (paper eq. 5): `MSE(t̂, t) + β·MSE(q̂/|q̂|, q)`, fixed β.
//!
//! As in the paper's text, the *predicted* quaternion is normalised before the comparison; the
//! target is unit with w ≥ 0 (from its matrix). Means are over batch × components.

use super::common::pose_from_tq;
use super::pose_loss::{LossParam, PoseLoss};
use super::two_term::{quat_residual, two_term, Penalty, Weights};
use crate::pose::Pose;

/// Default β = 500: inside the range Kendall et al. (PoseNet, 2015) report for indoor scenes
/// (120–750), the family 7-Scenes belongs to. Use [`PoseNetLoss::new`] for another value.
pub const DEFAULT_BETA: f64 = 500.0;

#[derive(Clone, Debug)]
pub struct PoseNetLoss {
    beta: f64,
    params: Vec<LossParam>,
}

impl PoseNetLoss {
    pub fn new(beta: f64) -> Self {
        PoseNetLoss {
            beta,
            params: Vec::new(),
        }
    }

    pub fn beta(&self) -> f64 {
        self.beta
    }
}

impl PoseLoss for PoseNetLoss {
    fn name(&self) -> &'static str {
        "posenet"
    }
    fn num_outputs(&self) -> usize {
        7
    }
    fn params(&self) -> &[LossParam] {
        &self.params
    }
    fn params_mut(&mut self) -> &mut [LossParam] {
        &mut self.params
    }
    fn value_and_grad_f64(
        &self,
        outputs: &[f64],
        params: &[Vec<f64>],
        targets: &[Pose],
        d_out: &mut [f64],
        d_params: &mut [Vec<f64>],
    ) -> f64 {
        two_term(
            self.name(),
            7,
            Weights::Fixed { beta: self.beta },
            Penalty::L2,
            outputs,
            params,
            targets,
            d_out,
            d_params,
            quat_residual,
        )
    }
    fn predict(&self, output: &[f32]) -> Pose {
        pose_from_tq(&output[..3], &output[3..7])
    }
}
