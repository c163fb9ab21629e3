//! The homoscedastic two-term losses with learned weights (`posenet-learned`, `logq`, `lie-l1`,
//! `lie-l2`): `e^{−s_t} m_t + s_t + e^{−s_r} m_r + s_r` over a translation and a rotation
//! penalty. One generic implementation carries the parameters and the value-and-gradient
//! plumbing; a loss is a [`Kind`]: its name, head, penalty, initial weights, rotation residual
//! and how its head's output becomes a pose.

use std::marker::PhantomData;

use super::common::pose_from_tq;
use super::kind::LossKind;
use super::pose_loss::{LossBatch, LossParam, PoseLoss};
use super::two_term::{two_term, Penalty, RotResidual, Weights};
use crate::pose::Pose;

/// What distinguishes one learned two-term loss.
pub trait Kind: Send + Sync + 'static {
    /// Which loss (its name and number of outputs, `t(3)` then the rotation part).
    const KIND: LossKind;
    /// Elementwise penalty of both terms.
    const PENALTY: Penalty;
    /// Initial `(s_t, s_r)` (`docs/reference.md`).
    const INIT: (f32, f32);
    /// The rotation residual of one image's outputs against its target, with its Jacobian.
    fn residual(out: &[f64], target: &Pose) -> RotResidual;
    /// One image's outputs -> pose; the default reads a `t(3), q(4)` head.
    fn predict(output: &[f32]) -> Pose {
        pose_from_tq(&output[..3], &output[3..7])
    }
}

/// A learned two-term loss of kind `K`, with parameters `loss.s_t`, `loss.s_r`.
pub struct Learned<K: Kind> {
    params: Vec<LossParam>,
    kind: PhantomData<K>,
}

impl<K: Kind> Learned<K> {
    /// With the kind's initial weights.
    pub fn new() -> Self {
        Self::with_init(K::INIT.0, K::INIT.1)
    }
    pub fn with_init(s_t: f32, s_r: f32) -> Self {
        Learned {
            params: vec![
                LossParam::new("loss.s_t", vec![s_t]),
                LossParam::new("loss.s_r", vec![s_r]),
            ],
            kind: PhantomData,
        }
    }
}

impl<K: Kind> Default for Learned<K> {
    fn default() -> Self {
        Self::new()
    }
}

// By hand: derives would ask for `K: Clone + Debug` though only the parameters are held.
impl<K: Kind> Clone for Learned<K> {
    fn clone(&self) -> Self {
        Learned {
            params: self.params.clone(),
            kind: PhantomData,
        }
    }
}

impl<K: Kind> std::fmt::Debug for Learned<K> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct(K::KIND.as_str())
            .field("params", &self.params)
            .finish()
    }
}

impl<K: Kind> PoseLoss for Learned<K> {
    fn kind(&self) -> LossKind {
        K::KIND
    }
    fn params(&self) -> &[LossParam] {
        &self.params
    }
    fn params_mut(&mut self) -> &mut [LossParam] {
        &mut self.params
    }
    fn batch_value_and_grad(&self, b: LossBatch<'_>) -> f64 {
        two_term(K::KIND, Weights::Learned, K::PENALTY, b, K::residual)
    }
    fn predict(&self, output: &[f32]) -> Pose {
        K::predict(output)
    }
}
