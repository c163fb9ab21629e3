//! The two-term losses' shared core (`posenet`, `posenet-learned`, `logq`, `lie-l1`, `lie-l2`):
//! translation and rotation residuals under an elementwise penalty, weighted fixed or learned.

use nalgebra::Vector4;

use super::common::{check_shapes, target_rt, QuatHead};
use super::kind::LossKind;
use super::pose_loss::LossBatch;
use crate::lie::quat;
use crate::pose::Pose;

/// Elementwise penalty of the homoscedastic losses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Penalty {
    /// |x| (gradient sign(x), 0 at 0 like PyTorch).
    L1,
    /// x².
    L2,
}

impl Penalty {
    pub(super) fn value(self, x: f64) -> f64 {
        match self {
            Penalty::L1 => x.abs(),
            Penalty::L2 => x * x,
        }
    }
    pub(super) fn deriv(self, x: f64) -> f64 {
        match self {
            Penalty::L1 => {
                if x > 0.0 {
                    1.0
                } else if x < 0.0 {
                    -1.0
                } else {
                    0.0
                }
            }
            Penalty::L2 => 2.0 * x,
        }
    }
}

/// How the translation and rotation means are weighted.
#[derive(Clone, Copy, Debug)]
pub(super) enum Weights {
    /// `m_t + β m_r`.
    Fixed { beta: f64 },
    /// `e^{−s_t} m_t + s_t + e^{−s_r} m_r + s_r`, params `[s_t], [s_r]`.
    Learned,
}

/// One image's rotation residual: `n` values with their Jacobian (`n × m`) with respect to the
/// `m` rotation outputs, which follow the 3 translation outputs.
pub struct RotResidual {
    pub(super) r: [f64; 4],
    pub(super) jac: [[f64; 4]; 4],
    pub(super) n: usize,
    pub(super) m: usize,
}

/// The shared core of `posenet`, `posenet-learned`, `logq`, `lie-l1`, `lie-l2`: translation
/// residual `t_out − t_gt`, a loss-specific rotation residual, an elementwise penalty, the means
/// over batch × components, then the weighting.
pub(super) fn two_term(
    kind: LossKind,
    weights: Weights,
    pen: Penalty,
    b: LossBatch<'_>,
    rot: impl Fn(&[f64], &Pose) -> RotResidual,
) -> f64 {
    let n_params: &[usize] = match weights {
        Weights::Fixed { .. } => &[],
        Weights::Learned => &[1, 1],
    };
    check_shapes(kind, n_params, &b);
    let k = kind.num_outputs();
    let (outputs, params, targets) = (b.outputs, b.params, b.targets);
    let (d_out, d_params) = (b.d_out, b.d_params);
    let b = targets.len();
    if b == 0 {
        for d in d_params.iter_mut() {
            d.iter_mut().for_each(|v| *v = 0.0);
        }
        return 0.0;
    }
    let (wt, wr) = match weights {
        Weights::Fixed { beta } => (1.0, beta),
        Weights::Learned => ((-params[0][0]).exp(), (-params[1][0]).exp()),
    };
    let mut sum_t = 0.0;
    let mut sum_r = 0.0;
    let mut n_r = 0;
    // First pass stores the penalty derivatives; scaling by weight / count comes after, once
    // the component count of the rotation residual is known.
    for (i, target) in targets.iter().enumerate() {
        let out = &outputs[i * k..(i + 1) * k];
        let d = &mut d_out[i * k..(i + 1) * k];
        d.iter_mut().for_each(|v| *v = 0.0);
        for j in 0..3 {
            let x = out[j] - target.t[j];
            sum_t += pen.value(x);
            d[j] = pen.deriv(x);
        }
        let res = rot(&out[3..], target);
        n_r = res.n;
        for a in 0..res.n {
            sum_r += pen.value(res.r[a]);
            let g = pen.deriv(res.r[a]);
            for c in 0..res.m {
                d[3 + c] += g * res.jac[a][c];
            }
        }
    }
    let mt = sum_t / (3 * b) as f64;
    let mr = sum_r / (n_r * b) as f64;
    let (gt, gr) = (wt / (3 * b) as f64, wr / (n_r * b) as f64);
    for i in 0..b {
        let d = &mut d_out[i * k..(i + 1) * k];
        d[..3].iter_mut().for_each(|v| *v *= gt);
        d[3..].iter_mut().for_each(|v| *v *= gr);
    }
    match weights {
        Weights::Fixed { .. } => wt * mt + wr * mr,
        Weights::Learned => {
            // d/ds (e^{−s} m + s) = 1 − e^{−s} m
            d_params[0][0] = 1.0 - wt * mt;
            d_params[1][0] = 1.0 - wr * mr;
            wt * mt + params[0][0] + wr * mr + params[1][0]
        }
    }
}

/// Rotation residual `q̂ − q_gt` (4 values) of the PoseNet losses, `q̂ = q/|q|`.
pub(super) fn quat_residual(raw: &[f64], target: &Pose) -> RotResidual {
    let raw = Vector4::new(raw[0], raw[1], raw[2], raw[3]);
    let q = quat::normalize(&raw).q;
    let qg = quat::normalize(&Vector4::from(target.q)).q;
    let j = quat::normalize_jacobian(&raw);
    RotResidual {
        r: std::array::from_fn(|a| q[a] - qg[a]),
        jac: std::array::from_fn(|a| std::array::from_fn(|c| j[(a, c)])),
        n: 4,
        m: 4,
    }
}

/// Rotation residual `φ = log(R_predᵀ R_gt)` of the Lie L1/L2 losses.
/// `R_pred → R_pred exp(ε^)` gives `R_err → exp(−ε^) R_err`, so `dφ/dε = −J_l⁻¹(φ)` and
/// `dφ/dq = −J_l⁻¹(φ)·D`.
pub(super) fn lie_rot_residual(raw: &[f64], target: &Pose) -> RotResidual {
    let h = QuatHead::new(&raw[..4]);
    let (rg, _) = target_rt(target);
    let phi = crate::lie::so3::log(&(h.r.transpose() * rg));
    let j = -(crate::lie::so3::left_jacobian_inv(&phi) * h.tangent);
    RotResidual {
        r: [phi.x, phi.y, phi.z, 0.0],
        jac: std::array::from_fn(|a| std::array::from_fn(|c| if a < 3 { j[(a, c)] } else { 0.0 })),
        n: 3,
        m: 4,
    }
}
