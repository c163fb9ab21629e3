//! `logq` (paper eq. 7, MapNet): `e^{−s_t} L1(t̂ − t) + s_t + e^{−s_r} L1(log q̂ − log q) + s_r`.
//!
//! The network outputs `t(3), log q(3)` directly; the target's `log q` is MapNet's
//! (hemisphere fixed by w ≥ 0, `arccos(w)·v/|v|`, computed stably). Initial values s_t = 0,
//! s_r = −3 (MapNet's s_x, s_q).

use nalgebra::{Vector3, Vector4};

use super::{two_term, LossParam, Penalty, PoseLoss, RotResidual, Weights};
use crate::lie::quat;
use crate::pose::Pose;

#[derive(Clone, Debug)]
pub struct LogQLoss {
    params: Vec<LossParam>,
}

impl LogQLoss {
    pub fn new() -> Self {
        Self::with_init(0.0, -3.0)
    }
    pub fn with_init(s_t: f32, s_r: f32) -> Self {
        LogQLoss {
            params: vec![
                LossParam::new("loss.s_t", vec![s_t]),
                LossParam::new("loss.s_r", vec![s_r]),
            ],
        }
    }
}

impl Default for LogQLoss {
    fn default() -> Self {
        Self::new()
    }
}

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

impl PoseLoss for LogQLoss {
    fn name(&self) -> &'static str {
        "logq"
    }
    fn num_outputs(&self) -> usize {
        6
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
            6,
            Weights::Learned,
            Penalty::L1,
            outputs,
            params,
            targets,
            d_out,
            d_params,
            logq_residual,
        )
    }
    /// `q = exp(log q)`, hemisphere fixed to w ≥ 0.
    fn predict(&self, output: &[f32]) -> Pose {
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
