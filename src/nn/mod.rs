//! Layers that own named parameters in a [`ParamStore`], with torchvision's initialisation.

use crate::autodiff::{Tape, Var};
use crate::ops::{self, conv2d::ConvCfg, BatchNormParams, Mode};
use crate::params::{ParamId, ParamStore};
use crate::tensor::Tensor;
use rand::Rng;
use rand_distr::{Distribution, Normal, Uniform};

/// A bias-free convolution.
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub weight: ParamId,
    pub cfg: ConvCfg,
}

impl Conv2d {
    /// This convolution with the batch-norm after it, for the folded inference ops.
    pub fn with_bn(&self, bn: &BatchNorm2d) -> ops::ConvBn {
        ops::ConvBn {
            w: self.weight,
            cfg: self.cfg,
            bn: bn.p,
        }
    }

    /// Kaiming-normal init with fan-out and the ReLU gain, as torchvision's ResNet does:
    /// std = √(2 / (c_out·k·k)).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        padding: usize,
        rng: &mut impl Rng,
    ) -> Conv2d {
        let std = (2.0 / (c_out * k * k) as f64).sqrt();
        let normal = Normal::new(0.0, std).expect("finite std");
        let data: Vec<f32> = (0..c_out * c_in * k * k)
            .map(|_| normal.sample(rng) as f32)
            .collect();
        let weight = store.add(
            &format!("{name}.weight"),
            Tensor::from_vec(&[c_out, c_in, k, k], data),
            true,
        );
        Conv2d {
            weight,
            cfg: ConvCfg::new(stride, padding),
        }
    }

    pub fn forward(&self, tape: &mut Tape, store: &ParamStore, x: Var) -> Var {
        ops::conv2d(tape, store, x, self.weight, self.cfg)
    }
}

/// Batch-norm with γ = 1, β = 0, running mean 0 and variance 1, momentum 0.1, eps 1e-5.
#[derive(Clone, Debug)]
pub struct BatchNorm2d {
    pub p: BatchNormParams,
}

impl BatchNorm2d {
    pub fn new(store: &mut ParamStore, name: &str, c: usize) -> BatchNorm2d {
        let weight = store.add(&format!("{name}.weight"), Tensor::full(&[c], 1.0), true);
        let bias = store.add(&format!("{name}.bias"), Tensor::zeros(&[c]), true);
        let running_mean = store.add(&format!("{name}.running_mean"), Tensor::zeros(&[c]), false);
        let running_var = store.add(
            &format!("{name}.running_var"),
            Tensor::full(&[c], 1.0),
            false,
        );
        BatchNorm2d {
            p: BatchNormParams {
                weight,
                bias,
                running_mean,
                running_var,
                momentum: 0.1,
                eps: 1e-5,
            },
        }
    }

    pub fn forward(&self, tape: &mut Tape, store: &mut ParamStore, x: Var, mode: Mode) -> Var {
        ops::batch_norm2d(tape, store, x, self.p, mode)
    }
}

/// A fully connected layer with bias, PyTorch's default init: weight and bias uniform in
/// ±1/√fan_in.
#[derive(Clone, Debug)]
pub struct Linear {
    pub weight: ParamId,
    pub bias: ParamId,
}

impl Linear {
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        n_in: usize,
        n_out: usize,
        rng: &mut impl Rng,
    ) -> Linear {
        let bound = 1.0 / (n_in as f32).sqrt();
        let u = Uniform::new_inclusive(-bound, bound);
        let w: Vec<f32> = (0..n_out * n_in).map(|_| u.sample(rng)).collect();
        let b: Vec<f32> = (0..n_out).map(|_| u.sample(rng)).collect();
        Linear {
            weight: store.add(
                &format!("{name}.weight"),
                Tensor::from_vec(&[n_out, n_in], w),
                true,
            ),
            bias: store.add(&format!("{name}.bias"), Tensor::from_vec(&[n_out], b), true),
        }
    }

    pub fn forward(&self, tape: &mut Tape, store: &ParamStore, x: Var) -> Var {
        ops::linear(tape, store, x, self.weight, Some(self.bias))
    }
}
