//! [`PoseLoss`], the interface every loss implements, and its learnable [`LossParam`]s.

use super::kind::LossKind;
use crate::pose::Pose;

/// A learnable loss parameter (`loss.s_t`, `loss.s_r`, `loss.base`).
#[derive(Clone, Debug, PartialEq)]
pub struct LossParam {
    pub name: String,
    pub value: Vec<f32>,
}

impl LossParam {
    pub(super) fn new(name: &str, value: Vec<f32>) -> Self {
        LossParam {
            name: name.to_string(),
            value,
        }
    }
}

/// One batch for [`PoseLoss::batch_value_and_grad`]: the network outputs, the loss's parameter
/// values and the targets, and the buffers the gradient is written to.
pub struct LossBatch<'a> {
    /// B·K row-major network outputs.
    pub outputs: &'a [f64],
    /// The loss's parameter values; `params[i]` matches `PoseLoss::params()[i]`.
    pub params: &'a [Vec<f64>],
    /// B ground-truth poses.
    pub targets: &'a [Pose],
    /// Overwritten with d loss / d outputs (B·K).
    pub d_out: &'a mut [f64],
    /// Overwritten with d loss / d params (one Vec per param, same lengths as `params`).
    pub d_params: &'a mut [Vec<f64>],
}

pub trait PoseLoss: Send + Sync {
    /// Which loss this is.
    fn kind(&self) -> LossKind;
    fn params(&self) -> &[LossParam];
    fn params_mut(&mut self) -> &mut [LossParam];

    /// The loss in f64 over one batch: returns the batch mean and overwrites the batch's
    /// gradient buffers. This is the exact computation every other entry point wraps.
    fn batch_value_and_grad(&self, b: LossBatch<'_>) -> f64;

    /// `"lie-full"` etc.
    fn name(&self) -> &'static str {
        self.kind().as_str()
    }
    /// K: 7, 7, 6, 7, 7, 28.
    fn num_outputs(&self) -> usize {
        self.kind().num_outputs()
    }

    /// The loss in f64 with explicit parameter values (`params[i]` matches `self.params()[i]`):
    /// returns the batch mean and overwrites `d_out` (B·K) and `d_params` with its gradient.
    /// [`PoseLoss::value_and_grad`] wraps it for f32.
    fn value_and_grad_f64(
        &self,
        outputs: &[f64],
        params: &[Vec<f64>],
        targets: &[Pose],
        d_out: &mut [f64],
        d_params: &mut [Vec<f64>],
    ) -> f64 {
        self.batch_value_and_grad(LossBatch {
            outputs,
            params,
            targets,
            d_out,
            d_params,
        })
    }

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
