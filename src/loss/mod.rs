//! Pose losses. Each gives the batch-mean loss, its exact gradient with respect to the network
//! outputs and with respect to its own learnable parameters, in closed form (no tape).
//!
//! Output layout per image (K numbers, row-major over the batch):
//! - `posenet`, `posenet-learned`, `lie-l1`, `lie-l2`: `t(3), q(4)`, q raw `[w, x, y, z]`,
//!   normalised inside the loss;
//! - `logq`: `t(3), log q(3)` (MapNet's half-angle quaternion log);
//! - `lie-full`: `t(3), q(4), lv(6), o(15)` (see `lie_full.rs`).
//!
//! "Mean" follows PyTorch's default reduction: over the batch *and* the components (e.g. MSE of
//! the B×3 translations), except `lie-full`, which is a mean over the batch of per-image NLLs.
//! Everything is computed in f64 and cast to f32 at the boundary.

mod kind;
mod learned;
mod lie_full;
mod lie_l1;
mod lie_l2;
mod logq;
mod posenet;
mod posenet_learned;

pub use kind::{build, LossKind, LOSS_NAMES};
pub use learned::{Kind as LearnedKind, Learned};
pub use lie_full::LieFullLoss;
pub use lie_l1::LieL1Loss;
pub use lie_l2::LieL2Loss;
pub use logq::LogQLoss;
pub use posenet::{PoseNetLoss, DEFAULT_BETA};
pub use posenet_learned::PoseNetLearnedLoss;

use nalgebra::{Matrix3, Matrix3x4, Vector3, Vector4};

use crate::lie::quat;
use crate::pose::Pose;

/// A learnable loss parameter (`loss.s_t`, `loss.s_r`, `loss.base`).
#[derive(Clone, Debug, PartialEq)]
pub struct LossParam {
    pub name: String,
    pub value: Vec<f32>,
}

impl LossParam {
    fn new(name: &str, value: Vec<f32>) -> Self {
        LossParam {
            name: name.to_string(),
            value,
        }
    }
}

pub trait PoseLoss: Send + Sync {
    /// `"lie-full"` etc.
    fn name(&self) -> &'static str;
    /// K: 7, 7, 6, 7, 7, 28.
    fn num_outputs(&self) -> usize;
    fn params(&self) -> &[LossParam];
    fn params_mut(&mut self) -> &mut [LossParam];

    /// The loss in f64 with explicit parameter values (`params[i]` matches `self.params()[i]`):
    /// returns the batch mean and overwrites `d_out` (B·K) and `d_params` with its gradient.
    /// This is the exact computation; [`PoseLoss::value_and_grad`] wraps it for f32.
    fn value_and_grad_f64(
        &self,
        outputs: &[f64],
        params: &[Vec<f64>],
        targets: &[Pose],
        d_out: &mut [f64],
        d_params: &mut [Vec<f64>],
    ) -> f64;

    /// outputs: B·K row-major network outputs; targets: B ground-truth poses.
    /// Returns the batch-mean loss (without any no-gradient constant); overwrites d_out (B·K)
    /// with d loss / d outputs and d_params (one Vec per param, same lengths as params()) with
    /// d loss / d params.
    fn value_and_grad(
        &self,
        outputs: &[f32],
        targets: &[Pose],
        d_out: &mut [f32],
        d_params: &mut [Vec<f32>],
    ) -> f64 {
        assert_eq!(d_out.len(), outputs.len(), "{}: d_out length", self.name());
        assert_eq!(
            d_params.len(),
            self.params().len(),
            "{}: d_params count",
            self.name()
        );
        let out64: Vec<f64> = outputs.iter().map(|&v| f64::from(v)).collect();
        let p64: Vec<Vec<f64>> = self
            .params()
            .iter()
            .map(|p| p.value.iter().map(|&v| f64::from(v)).collect())
            .collect();
        let mut d64 = vec![0.0; outputs.len()];
        let mut dp64: Vec<Vec<f64>> = p64.iter().map(|p| vec![0.0; p.len()]).collect();
        let v = self.value_and_grad_f64(&out64, &p64, targets, &mut d64, &mut dp64);
        for (d, s) in d_out.iter_mut().zip(&d64) {
            *d = *s as f32;
        }
        for (d, s) in d_params.iter_mut().zip(&dp64) {
            d.clear();
            d.extend(s.iter().map(|&v| v as f32));
        }
        v
    }

    /// The reported constant (6·log√(2π) for lie-full, 0 otherwise); it has no gradient.
    fn constant(&self) -> f64 {
        0.0
    }

    /// One image's K outputs -> predicted pose (unit quaternion, w >= 0).
    fn predict(&self, output: &[f32]) -> Pose;

    /// lie-full: predicted 6x6 covariance Σ (order [ρ, φ]); None for other losses.
    fn covariance(&self, _output: &[f32]) -> Option<[[f64; 6]; 6]> {
        None
    }
}

// ---------------------------------------------------------------------------------------------
// Shared pieces.

/// Panics (programmer error) unless the buffers fit `targets.len()` images of `k` outputs.
#[allow(clippy::too_many_arguments)]
fn check_shapes(
    name: &str,
    k: usize,
    outputs: &[f64],
    n_params: &[usize],
    params: &[Vec<f64>],
    targets: &[Pose],
    d_out: &[f64],
    d_params: &[Vec<f64>],
) {
    assert_eq!(
        outputs.len(),
        targets.len() * k,
        "{name}: outputs must be B*{k}"
    );
    assert_eq!(d_out.len(), outputs.len(), "{name}: d_out length");
    assert_eq!(params.len(), n_params.len(), "{name}: parameter count");
    assert_eq!(d_params.len(), n_params.len(), "{name}: d_params count");
    for (i, &n) in n_params.iter().enumerate() {
        assert_eq!(params[i].len(), n, "{name}: parameter {i} length");
        assert_eq!(d_params[i].len(), n, "{name}: d_params[{i}] length");
    }
}

/// The rotation part of a `t(3), q(4)` head.
struct QuatHead {
    r: Matrix3<f64>,
    /// `R(q + dq) ≈ R exp((D dq)^)`.
    tangent: Matrix3x4<f64>,
}

impl QuatHead {
    fn new(raw: &[f64]) -> Self {
        let raw = Vector4::new(raw[0], raw[1], raw[2], raw[3]);
        let q = quat::normalize(&raw).q;
        QuatHead {
            r: quat::to_rotation(&q),
            tangent: quat::tangent_jacobian(&raw),
        }
    }
}

/// Predicted pose from `t(3)` and a raw quaternion (normalised, `w ≥ 0`).
fn pose_from_tq(t: &[f32], q: &[f32]) -> Pose {
    let raw = Vector4::new(q[0], q[1], q[2], q[3]).map(f64::from);
    let mut q = quat::normalize(&raw).q;
    if q[0] < 0.0 {
        q = -q;
    }
    Pose {
        t: [t[0], t[1], t[2]].map(f64::from),
        q: q.into(),
    }
}

/// Target rotation and translation (quaternion normalised).
fn target_rt(p: &Pose) -> (Matrix3<f64>, Vector3<f64>) {
    let q = quat::normalize(&Vector4::from(p.q)).q;
    (quat::to_rotation(&q), Vector3::from(p.t))
}

/// Elementwise penalty of the homoscedastic losses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Penalty {
    /// |x| (gradient sign(x), 0 at 0 like PyTorch).
    L1,
    /// x².
    L2,
}

impl Penalty {
    fn value(self, x: f64) -> f64 {
        match self {
            Penalty::L1 => x.abs(),
            Penalty::L2 => x * x,
        }
    }
    fn deriv(self, x: f64) -> f64 {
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
enum Weights {
    /// `m_t + β m_r`.
    Fixed { beta: f64 },
    /// `e^{−s_t} m_t + s_t + e^{−s_r} m_r + s_r`, params `[s_t], [s_r]`.
    Learned,
}

/// One image's rotation residual: `n` values with their Jacobian (`n × m`) with respect to the
/// `m` rotation outputs, which follow the 3 translation outputs.
pub struct RotResidual {
    r: [f64; 4],
    jac: [[f64; 4]; 4],
    n: usize,
    m: usize,
}

/// The shared core of `posenet`, `posenet-learned`, `logq`, `lie-l1`, `lie-l2`: translation
/// residual `t_out − t_gt`, a loss-specific rotation residual, an elementwise penalty, the means
/// over batch × components, then the weighting.
#[allow(clippy::too_many_arguments)]
fn two_term(
    name: &str,
    k: usize,
    weights: Weights,
    pen: Penalty,
    outputs: &[f64],
    params: &[Vec<f64>],
    targets: &[Pose],
    d_out: &mut [f64],
    d_params: &mut [Vec<f64>],
    rot: impl Fn(&[f64], &Pose) -> RotResidual,
) -> f64 {
    let n_params: &[usize] = match weights {
        Weights::Fixed { .. } => &[],
        Weights::Learned => &[1, 1],
    };
    check_shapes(name, k, outputs, n_params, params, targets, d_out, d_params);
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
fn quat_residual(raw: &[f64], target: &Pose) -> RotResidual {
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
fn lie_rot_residual(raw: &[f64], target: &Pose) -> RotResidual {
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
