//! `logq` (paper eq. 7, MapNet): `e^{−s_t} L1(t̂ − t) + s_t + e^{−s_r} L1(log q̂ − log q) + s_r`.
//!
//! The network outputs `t(3), log q(3)` directly; the target's `log q` is MapNet's
//! (hemisphere fixed by w ≥ 0, `arccos(w)·v/|v|`, computed stably). Initial values s_t = 0,
//! s_r = −3 (MapNet's s_x, s_q).

use nalgebra::{Vector3, Vector4};

use super::kind::LossKind;
use super::learned::{Kind, Learned};
use super::two_term::{Penalty, RotResidual};
use crate::lie::quat;
use crate::pose::Pose;

pub struct LogQ;

impl Kind for LogQ {
    const KIND: LossKind = LossKind::LogQ;
    const PENALTY: Penalty = Penalty::L1;
    const INIT: (f32, f32) = (0.0, -3.0);
    fn residual(out: &[f64], target: &Pose) -> RotResidual {
        logq_residual(out, target)
    }
    /// `q = exp(log q)`, hemisphere fixed to w ≥ 0.
    fn predict(output: &[f32]) -> Pose {
        let u = Vector3::new(output[3], output[4], output[5]).map(f64::from);
        let mut q = quat::exp_pure(&u);
        if q[0] < 0.0 {
            q = -q;
        }
        Pose {
            t: [output[0], output[1], output[2]].map(f64::from),
            q: q.into(),
        }
    }
}

pub type LogQLoss = Learned<LogQ>;

fn logq_residual(out: &[f64], target: &Pose) -> RotResidual {
    let qg = quat::normalize(&Vector4::from(target.q)).q;
    let lg = quat::log_unit(&qg);
    RotResidual {
        r: [out[0] - lg.x, out[1] - lg.y, out[2] - lg.z, 0.0],
        jac: std::array::from_fn(|a| std::array::from_fn(|c| if a == c { 1.0 } else { 0.0 })),
        n: 3,
        m: 3,
    }
}
