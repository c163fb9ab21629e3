//! Batch normalisation over (N, H, W) per channel, with PyTorch's semantics: training mode
//! normalises with the biased batch variance and updates the running statistics with momentum
//! 0.1 and the unbiased variance; evaluation mode uses the running statistics.
//!
//! Saves its input (not the normalised x̂): the next op (ReLU) overwrites the output in place,
//! and x̂ is recomputed from x, the mean and 1/σ in backward.

use super::Mode;
use crate::autodiff::{Tape, Var};
use crate::params::{ParamId, ParamStore};
use crate::tensor::Tensor;
use rayon::prelude::*;

/// The four tensors of one batch-norm layer.
#[derive(Clone, Copy, Debug)]
pub struct BatchNormParams {
    pub weight: ParamId,
    pub bias: ParamId,
    pub running_mean: ParamId,
    pub running_var: ParamId,
    pub momentum: f32,
    pub eps: f32,
}

/// Per-channel mean and biased variance, accumulated in f64 (a 256×341 plane in f32 loses digits).
fn channel_stats(x: &[f32], n: usize, c: usize, hw: usize) -> (Vec<f64>, Vec<f64>) {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let mut s = 0.0f64;
            for i in 0..n {
                let p = &x[(i * c + ch) * hw..(i * c + ch + 1) * hw];
                s += p.iter().map(|&v| v as f64).sum::<f64>();
            }
            let m = s / (n * hw) as f64;
            let mut q = 0.0f64;
            for i in 0..n {
                let p = &x[(i * c + ch) * hw..(i * c + ch + 1) * hw];
                q += p
                    .iter()
                    .map(|&v| {
                        let d = v as f64 - m;
                        d * d
                    })
                    .sum::<f64>();
            }
            (m, q / (n * hw) as f64)
        })
        .unzip()
}

/// batch_norm2d(x) for x `[N, C, H, W]`. In training mode it also updates the running
/// statistics in `params`.
pub fn batch_norm2d(
    tape: &mut Tape,
    params: &mut ParamStore,
    x: Var,
    p: BatchNormParams,
    mode: Mode,
) -> Var {
    let s = tape.shape(&x).to_vec();
    assert_eq!(s.len(), 4, "batch_norm2d: input must be NCHW, got {s:?}");
    let (n, c, hw) = (s[0], s[1], s[2] * s[3]);
    assert_eq!(
        params.get(p.weight).shape(),
        &[c],
        "batch_norm2d: weight must have one value per channel"
    );
    let (mean, invstd): (Vec<f32>, Vec<f32>) = match mode {
        Mode::Train => {
            let count = n * hw;
            assert!(
                count > 1,
                "batch_norm2d: training mode needs more than one value per channel, got input {s:?}"
            );
            let (m, v) = channel_stats(tape.value(&x).data(), n, c, hw);
            let mom = p.momentum as f64;
            let unbias = count as f64 / (count - 1) as f64;
            let rm = params.get_mut(p.running_mean).data_mut();
            for (r, &mi) in rm.iter_mut().zip(&m) {
                *r = ((1.0 - mom) * *r as f64 + mom * mi) as f32;
            }
            let rv = params.get_mut(p.running_var).data_mut();
            for (r, &vi) in rv.iter_mut().zip(&v) {
                *r = ((1.0 - mom) * *r as f64 + mom * vi * unbias) as f32;
            }
            (
                m.iter().map(|&v| v as f32).collect(),
                v.iter()
                    .map(|&v| (1.0 / (v + p.eps as f64).sqrt()) as f32)
                    .collect(),
            )
        }
        Mode::Eval => (
            params.get(p.running_mean).data().to_vec(),
            params
                .get(p.running_var)
                .data()
                .iter()
                .map(|&v| 1.0 / (v + p.eps).sqrt())
                .collect(),
        ),
    };
    let gamma = params.get(p.weight).data();
    let beta = params.get(p.bias).data();
    let mut y = Tensor::zeros(&s);
    {
        let xv = tape.value(&x).data();
        y.data_mut()
            .par_chunks_mut(hw)
            .zip(xv.par_chunks(hw))
            .enumerate()
            .for_each(|(plane, (yp, xp))| {
                let ch = plane % c;
                let a = gamma[ch] * invstd[ch];
                let b = beta[ch] - mean[ch] * a;
                for (o, &v) in yp.iter_mut().zip(xp) {
                    *o = v * a + b;
                }
            });
    }
    let trainable = params.param(p.weight).trainable || params.param(p.bias).trainable;
    let xid = x.id();
    tape.record(y, vec![x], &[xid], trainable, move |dy, ctx| {
        let xv = ctx.saved(xid).data();
        let dyv = dy.data();
        // Per-channel Σdy and Σdy·x̂, in f64.
        let (sdy, sdyx): (Vec<f64>, Vec<f64>) = (0..c)
            .into_par_iter()
            .map(|ch| {
                let (mut a, mut b) = (0.0f64, 0.0f64);
                for i in 0..n {
                    let o = (i * c + ch) * hw;
                    for j in o..o + hw {
                        let d = dyv[j] as f64;
                        a += d;
                        b += d * ((xv[j] - mean[ch]) * invstd[ch]) as f64;
                    }
                }
                (a, b)
            })
            .unzip();
        if ctx.needs_grad(xid) {
            let gamma = ctx.params.get(p.weight).data();
            let mut dx = Tensor::zeros(&[n, c, s[2], s[3]]);
            let cnt = (n * hw) as f64;
            dx.data_mut()
                .par_chunks_mut(hw)
                .enumerate()
                .for_each(|(plane, dxp)| {
                    let ch = plane % c;
                    let o = plane * hw;
                    let k = gamma[ch] * invstd[ch];
                    match mode {
                        Mode::Train => {
                            let mdy = (sdy[ch] / cnt) as f32;
                            let mdyx = (sdyx[ch] / cnt) as f32;
                            for (j, d) in dxp.iter_mut().enumerate() {
                                let xh = (xv[o + j] - mean[ch]) * invstd[ch];
                                *d = k * (dyv[o + j] - mdy - xh * mdyx);
                            }
                        }
                        Mode::Eval => {
                            for (j, d) in dxp.iter_mut().enumerate() {
                                *d = k * dyv[o + j];
                            }
                        }
                    }
                });
            ctx.accumulate(xid, dx);
        }
        if ctx.params.param(p.weight).trainable {
            let g: Vec<f32> = sdyx.iter().map(|&v| v as f32).collect();
            ctx.param_grads.accumulate_slice(p.weight, &[c], &g);
        }
        if ctx.params.param(p.bias).trainable {
            let g: Vec<f32> = sdy.iter().map(|&v| v as f32).collect();
            ctx.param_grads.accumulate_slice(p.bias, &[c], &g);
        }
    })
}
