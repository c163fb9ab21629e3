//! `posenet-learned` (paper eq. 6): `e^{−s_t} MSE(t̂, t) + s_t + e^{−s_r} MSE(q̂/|q̂|, q) + s_r`.
//!
//! The paper's s_x, s_q are named `loss.s_t`, `loss.s_r` here like the other losses. Initial
//! values s_t = 0, s_r = −3 (Kendall & Cipolla 2017, the same as MapNet's defaults for `logq`).

use super::kind::LossKind;
use super::learned::{Kind, Learned};
use super::two_term::{quat_residual, Penalty, RotResidual};
use crate::pose::Pose;

pub struct PoseNetLearned;

impl Kind for PoseNetLearned {
    const KIND: LossKind = LossKind::PoseNetLearned;
    const PENALTY: Penalty = Penalty::L2;
    const INIT: (f32, f32) = (0.0, -3.0);
    fn residual(out: &[f64], target: &Pose) -> RotResidual {
        quat_residual(out, target)
    }
}

pub type PoseNetLearnedLoss = Learned<PoseNetLearned>;
