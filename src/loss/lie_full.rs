//! `lie-full` (paper eqs. 10–12): heteroscedastic concentrated-Gaussian NLL on SE(3).
//!
//! Per image, outputs `t(3), q(4) raw, p(6), o(15)`:
//! - `μ = (R(q/|q|), t)`, `δ = log_SE3(μ⁻¹ X_gt)` ordered `[ρ, φ]`;
//! - log-variances `lv_i = logsumexp(p_i, base_i)` (variance `e^{p_i} + e^{base_i}`, a floor
//!   learned in `loss.base`, initial −3);
//! - upper-triangular precision factor `U` (`Σ⁻¹ = UᵀU`): `U_ii = e^{−lv_i/2}`,
//!   `U_ij = e^{−lv_i/2} o_k` for i < j, k row-major over (0,1), (0,2) … (4,5);
//! - loss = mean over the batch of `½‖Uδ‖² + ½ Σ lv_i`; the constant `6·log√(2π)` is reported
//!   by [`PoseLoss::constant`] and not included.
//!
//! Gradient, with `z = Uδ`: `∂/∂δ = Uᵀz`; `∂/∂lv_i = ½ − ½ z_i²`; `∂/∂o_k = z_i δ_j e^{−lv_i/2}`.
//! For μ: perturbing `μ → μ exp(ε)` gives `μ⁻¹X → exp(−ε) μ⁻¹X`, so `∂δ/∂ε = −𝒥_l⁻¹(δ)`; a
//! translation step `dt` is `ε_ρ = Rᵀ dt` and a raw-quaternion step `dq` is `ε_φ = D dq`.

use nalgebra::{Matrix6, Vector3, Vector6};

use super::common::{check_shapes, pose_from_tq, target_rt, QuatHead};
use super::kind::LossKind;
use super::pose_loss::{LossBatch, LossParam, PoseLoss};
use crate::lie::{se3, Se3};
use crate::pose::Pose;

const K: usize = LossKind::LieFull.num_outputs();
/// Index pairs (i, j), i < j, of the 15 off-diagonals, row-major.
const OFF: [(usize, usize); 15] = {
    let mut out = [(0, 0); 15];
    let mut k = 0;
    let mut i = 0;
    while i < 6 {
        let mut j = i + 1;
        while j < 6 {
            out[k] = (i, j);
            k += 1;
            j += 1;
        }
        i += 1;
    }
    out
};

#[derive(Clone, Debug)]
pub struct LieFullLoss {
    params: Vec<LossParam>,
}

impl LieFullLoss {
    pub fn new() -> Self {
        Self::with_base([-3.0; 6])
    }
    pub fn with_base(base: [f32; 6]) -> Self {
        LieFullLoss {
            params: vec![LossParam::new("loss.base", base.to_vec())],
        }
    }
}

impl Default for LieFullLoss {
    fn default() -> Self {
        Self::new()
    }
}

/// `log(e^p + e^b)` and `σ(p − b) = ∂/∂p` (so `∂/∂b = 1 − σ`), without overflow.
fn logsumexp2(p: f64, b: f64) -> (f64, f64) {
    let m = p.max(b);
    let e = (-(p - b).abs()).exp(); // ≤ 1
    let lv = m + e.ln_1p();
    let sig = if p >= b {
        1.0 / (1.0 + e)
    } else {
        e / (1.0 + e)
    };
    (lv, sig)
}

/// The log-variances and U of one image (outputs 7..28) under the floor `base`.
fn precision_factor(out: &[f64], base: &[f64]) -> ([f64; 6], [f64; 6], Matrix6<f64>) {
    let mut lv = [0.0; 6];
    let mut sig = [0.0; 6];
    let mut u = Matrix6::zeros();
    for i in 0..6 {
        (lv[i], sig[i]) = logsumexp2(out[7 + i], base[i]);
        u[(i, i)] = (-0.5 * lv[i]).exp();
    }
    for (k, &(i, j)) in OFF.iter().enumerate() {
        u[(i, j)] = u[(i, i)] * out[13 + k];
    }
    (lv, sig, u)
}

impl PoseLoss for LieFullLoss {
    fn kind(&self) -> LossKind {
        LossKind::LieFull
    }
    fn params(&self) -> &[LossParam] {
        &self.params
    }
    fn params_mut(&mut self) -> &mut [LossParam] {
        &mut self.params
    }

    fn batch_value_and_grad(&self, b: LossBatch<'_>) -> f64 {
        check_shapes(LossKind::LieFull, &[6], &b);
        let (outputs, params, targets) = (b.outputs, b.params, b.targets);
        let (d_out, d_params) = (b.d_out, b.d_params);
        let base = &params[0];
        let d_base = &mut d_params[0];
        d_base.iter_mut().for_each(|v| *v = 0.0);
        let b = targets.len();
        if b == 0 {
            return 0.0;
        }
        let scale = 1.0 / b as f64;
        let mut total = 0.0;
        for (n, target) in targets.iter().enumerate() {
            let out = &outputs[n * K..(n + 1) * K];
            let d = &mut d_out[n * K..(n + 1) * K];
            let t = Vector3::new(out[0], out[1], out[2]);
            let head = QuatHead::new(&out[3..7]);
            let mu = Se3::new(head.r, t);
            let (rg, tg) = target_rt(target);
            let delta = (mu.inverse() * Se3::new(rg, tg)).log();
            let (lv, sig, u) = precision_factor(out, base);
            let z = u * delta;
            total += 0.5 * z.norm_squared() + 0.5 * lv.iter().sum::<f64>();

            // μ: ∂/∂ε = −𝒥_l⁻¹(δ)ᵀ Uᵀ z.
            let g_eps: Vector6<f64> =
                -(se3::left_jacobian_inv(&delta).transpose() * (u.transpose() * z));
            let g_t = head.r * Vector3::new(g_eps[0], g_eps[1], g_eps[2]);
            let g_q = head.tangent.transpose() * Vector3::new(g_eps[3], g_eps[4], g_eps[5]);
            for j in 0..3 {
                d[j] = scale * g_t[j];
            }
            for j in 0..4 {
                d[3 + j] = scale * g_q[j];
            }
            for i in 0..6 {
                let g_lv = 0.5 - 0.5 * z[i] * z[i];
                d[7 + i] = scale * g_lv * sig[i];
                d_base[i] += scale * g_lv * (1.0 - sig[i]);
            }
            for (k, &(i, j)) in OFF.iter().enumerate() {
                d[13 + k] = scale * z[i] * delta[j] * u[(i, i)];
            }
        }
        total * scale
    }

    /// `6·log√(2π) = 3·log(2π)`.
    fn constant(&self) -> f64 {
        3.0 * (2.0 * std::f64::consts::PI).ln()
    }

    fn predict(&self, output: &[f32]) -> Pose {
        pose_from_tq(&output[..3], &output[3..7])
    }

    /// `Σ = (UᵀU)⁻¹ = U⁻¹U⁻ᵀ`, U⁻¹ by back substitution (U is upper triangular with a positive
    /// diagonal, so this never fails).
    fn covariance(&self, output: &[f32]) -> Option<[[f64; 6]; 6]> {
        let out: Vec<f64> = output[..K].iter().map(|&v| f64::from(v)).collect();
        let base: Vec<f64> = self.params[0].value.iter().map(|&v| f64::from(v)).collect();
        let (_, _, u) = precision_factor(&out, &base);
        let mut v = Matrix6::<f64>::zeros();
        for j in 0..6 {
            v[(j, j)] = 1.0 / u[(j, j)];
            for i in (0..j).rev() {
                let s: f64 = (i + 1..=j).map(|k| u[(i, k)] * v[(k, j)]).sum();
                v[(i, j)] = -s / u[(i, i)];
            }
        }
        let sigma = v * v.transpose();
        Some(std::array::from_fn(|i| {
            std::array::from_fn(|j| sigma[(i, j)])
        }))
    }
}

/// Default initial `loss.base` of `train`: −9 (σ floor e^{−4.5} ≈ 0.011 m / 0.64°), below the
/// errors' scale, so the network's own variances carry Σ (`docs/uncertainty.md`, "the variance floor"). The reference's −3 is
/// `--floor-init -3`.
pub const FLOOR_INIT: f32 = -9.0;

/// Sets lie-full's initial floor (`loss.base`, all six entries); `None` keeps the loss default.
pub fn set_floor_init(loss: &mut dyn PoseLoss, floor: Option<f32>) -> Result<(), FloorError> {
    let Some(f) = floor else { return Ok(()) };
    if !f.is_finite() {
        return Err(FloorError::NotFinite(f));
    }
    match loss.params_mut().iter_mut().find(|p| p.name == "loss.base") {
        Some(p) => p.value.iter_mut().for_each(|v| *v = f),
        None => return Err(FloorError::NotLieFull(loss.name().to_string())),
    }
    Ok(())
}

/// Why `--floor-init` was refused.
#[derive(Debug, thiserror::Error)]
pub enum FloorError {
    #[error("--floor-init must be finite (got {0})")]
    NotFinite(f32),
    #[error("--floor-init applies to lie-full only, not {0}")]
    NotLieFull(String),
}
