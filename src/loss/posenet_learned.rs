//! `posenet-learned` (paper eq. 6): `e^{−s_t} MSE(t̂, t) + s_t + e^{−s_r} MSE(q̂/|q̂|, q) + s_r`.
//!
//! The paper's s_x, s_q are named `loss.s_t`, `loss.s_r` here like the other losses. Initial
//! values s_t = 0, s_r = −3 (Kendall & Cipolla 2017, the same as MapNet's defaults for `logq`).

use super::{pose_from_tq, quat_residual, two_term, LossParam, Penalty, PoseLoss, Weights};
use crate::pose::Pose;

#[derive(Clone, Debug)]
pub struct PoseNetLearnedLoss {
    params: Vec<LossParam>,
}

impl PoseNetLearnedLoss {
    pub fn new() -> Self {
        Self::with_init(0.0, -3.0)
    }
    pub fn with_init(s_t: f32, s_r: f32) -> Self {
        PoseNetLearnedLoss {
            params: vec![
                LossParam::new("loss.s_t", vec![s_t]),
                LossParam::new("loss.s_r", vec![s_r]),
            ],
        }
    }
}

impl Default for PoseNetLearnedLoss {
    fn default() -> Self {
        Self::new()
    }
}

impl PoseLoss for PoseNetLearnedLoss {
    fn name(&self) -> &'static str {
        "posenet-learned"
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
            Weights::Learned,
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
