//! `lie-l2` (Table I, "LiePoseNet L2"):
//! `e^{−s_t} MSE(t̂, t) + s_t + e^{−s_r} MSE(φ, 0) + s_r`,
//! `φ = log_SO3(R_predᵀ R_gt)`, R_pred from the normalised raw quaternion.
//! Initial values s_t = −3, s_r = −3 (`docs/reference.md`).

use super::kind::LossKind;
use super::learned::{Kind, Learned};
use super::two_term::{lie_rot_residual, Penalty, RotResidual};
use crate::pose::Pose;

pub struct LieL2;

impl Kind for LieL2 {
    const KIND: LossKind = LossKind::LieL2;
    const PENALTY: Penalty = Penalty::L2;
    const INIT: (f32, f32) = (-3.0, -3.0);
    fn residual(out: &[f64], target: &Pose) -> RotResidual {
        lie_rot_residual(out, target)
    }
}

pub type LieL2Loss = Learned<LieL2>;
