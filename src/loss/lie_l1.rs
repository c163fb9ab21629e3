//! `lie-l1` (Table I, "LiePoseNet L1"):
//! `e^{−s_t} L1(t̂ − t) + s_t + e^{−s_r} L1(φ) + s_r`,
//! `φ = log_SO3(R_predᵀ R_gt)`, R_pred from the normalised raw quaternion.
//! Initial values s_t = −3, s_r = 0 (REFERENCE.md).

use super::{lie_rot_residual, pose_from_tq, two_term, LossParam, Penalty, PoseLoss, Weights};
use crate::pose::Pose;

#[derive(Clone, Debug)]
pub struct LieL1Loss {
    params: Vec<LossParam>,
}

impl LieL1Loss {
    pub fn new() -> Self {
        Self::with_init(-3.0, 0.0)
    }
    pub fn with_init(s_t: f32, s_r: f32) -> Self {
        LieL1Loss {
            params: vec![
                LossParam::new("loss.s_t", vec![s_t]),
                LossParam::new("loss.s_r", vec![s_r]),
            ],
        }
    }
}

impl Default for LieL1Loss {
    fn default() -> Self {
        Self::new()
    }
}

impl PoseLoss for LieL1Loss {
    fn name(&self) -> &'static str {
        "lie-l1"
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
            Penalty::L1,
            outputs,
            params,
            targets,
            d_out,
            d_params,
            lie_rot_residual,
        )
    }
    fn predict(&self, output: &[f32]) -> Pose {
        pose_from_tq(&output[..3], &output[3..7])
    }
}
