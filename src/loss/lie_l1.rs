//! `lie-l1` (Table I, "LiePoseNet L1"):
//! `e^{−s_t} L1(t̂ − t) + s_t + e^{−s_r} L1(φ) + s_r`,
//! `φ = log_SO3(R_predᵀ R_gt)`, R_pred from the normalised raw quaternion.
//! Initial values s_t = −3, s_r = 0 (`docs/reference.md`).

use super::kind::LossKind;
use super::learned::{Kind, Learned};
use super::two_term::{lie_rot_residual, Penalty, RotResidual};
use crate::pose::Pose;

pub struct LieL1;

impl Kind for LieL1 {
    const KIND: LossKind = LossKind::LieL1;
    const PENALTY: Penalty = Penalty::L1;
    const INIT: (f32, f32) = (-3.0, 0.0);
    fn residual(out: &[f64], target: &Pose) -> RotResidual {
        lie_rot_residual(out, target)
    }
}

pub type LieL1Loss = Learned<LieL1>;
