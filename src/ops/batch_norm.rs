//! Batch normalisation over (N, H, W) per channel, with PyTorch's semantics: training mode
//! normalises with the biased batch variance and updates the running statistics with momentum
//! 0.1 and the unbiased variance; evaluation mode uses the running statistics.
//!
//! Saves its input (not the normalised x̂): the next op (ReLU) overwrites the output in place,
//! and x̂ is recomputed from x, the mean and 1/σ in backward.

use super::common::Mode;
use crate::autodiff::{Tape, Var};
use crate::params::{ParamId, ParamStore};
use crate::tensor::Tensor;
use rayon::prelude::*;
use std::sync::{Arc, RwLock};

/// Sync batch-norm's one hook: replaces a buffer of per-channel f64 sums by their sums over
/// every process of a data-parallel run (see `dist`). While one is set, training-mode
/// batch-norm normalises with the statistics of the whole global batch and its backward uses
/// the whole batch's Σdy and Σdy·x̂.
pub type ChannelReducer = Arc<dyn Fn(&mut [f64]) + Send + Sync>;

static REDUCER: RwLock<Option<ChannelReducer>> = RwLock::new(None);

/// Sets (or, with `None`, clears) the process-wide [`ChannelReducer`].
pub fn set_channel_reducer(r: Option<ChannelReducer>) {
    *REDUCER.write().unwrap_or_else(|e| e.into_inner()) = r;
}

pub(crate) fn channel_reducer() -> Option<ChannelReducer> {
    REDUCER.read().unwrap_or_else(|e| e.into_inner()).clone()
}

/// Training statistics over every process's batch: `sum(ch)` and `sq(ch, m)` are this
/// process's Σx and Σ(x−m)² for channel `ch`. Two reductions (the sums with the count, then
/// the centred squares), so the variance is as accurate as the single-process two-pass one.
/// Returns the mean, the biased variance and the global count.
pub(crate) fn reduced_stats(
    c: usize,
    local_count: usize,
    reduce: &ChannelReducer,
    sum: impl Fn(usize) -> f64 + Sync,
    sq: impl Fn(usize, f32) -> f64 + Sync,
) -> (Vec<f64>, Vec<f64>, usize) {
    let mut s: Vec<f64> = (0..c).into_par_iter().map(&sum).collect();
    s.push(local_count as f64);
    reduce(&mut s);
    let count = s[c];
    let m: Vec<f64> = s[..c].iter().map(|&v| v / count).collect();
    let mut q: Vec<f64> = (0..c)
        .into_par_iter()
        .map(|ch| sq(ch, m[ch] as f32))
        .collect();
    reduce(&mut q);
    // The centring used the rounded mean; correct the variance for it exactly.
    let v = q
        .iter()
        .zip(&m)
        .map(|(&q, &m)| {
            let dm = m - m as f32 as f64;
            (q / count - dm * dm).max(0.0)
        })
        .collect();
    (m, v, count as usize)
}

/// Local per-channel sums `(Σdy, Σdy·x̂)` → the sums over every process, when a reducer is set.
pub(crate) fn reduce_sums(
    reduce: Option<&ChannelReducer>,
    a: &[f64],
    b: &[f64],
) -> Option<(Vec<f64>, Vec<f64>)> {
    let r = reduce?;
    let mut buf = [a, b].concat();
    r(&mut buf);
    let b2 = buf.split_off(a.len());
    Some((buf, b2))
}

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
    let reducer = channel_reducer().filter(|_| mode == Mode::Train);
    let mut count = n * hw;
    let (mean, invstd): (Vec<f32>, Vec<f32>) = match mode {
        Mode::Train => {
            let xv = tape.value(&x).data();
            let (m, v) = match &reducer {
                Some(r) => {
                    let planes = |ch: usize| (0..n).map(move |i| &xv[(i * c + ch) * hw..][..hw]);
                    let (m, v, total) = reduced_stats(
                        c,
                        count,
                        r,
                        |ch| planes(ch).flatten().map(|&v| v as f64).sum(),
                        |ch, m| {
                            planes(ch)
                                .flatten()
                                .map(|&v| ((v - m) as f64).powi(2))
                                .sum()
                        },
                    );
                    count = total;
                    (m, v)
                }
                None => channel_stats(xv, n, c, hw),
            };
            assert!(
                count > 1,
                "batch_norm2d: training mode needs more than one value per channel, got input {s:?}"
            );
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
        // dx needs the sums over the whole (global) batch; the parameter gradients stay local
        // (they are reduced with the other gradients).
        let global = reduce_sums(reducer.as_ref(), &sdy, &sdyx);
        if ctx.needs_grad(xid) {
            let (gy, gyx) = global.as_ref().map_or((&sdy, &sdyx), |(a, b)| (a, b));
            let gamma = ctx.params.get(p.weight).data();
            let mut dx = Tensor::zeros(&[n, c, s[2], s[3]]);
            let cnt = count as f64;
            dx.data_mut()
                .par_chunks_mut(hw)
                .enumerate()
                .for_each(|(plane, dxp)| {
                    let ch = plane % c;
                    let o = plane * hw;
                    let k = gamma[ch] * invstd[ch];
                    match mode {
                        Mode::Train => {
                            let mdy = (gy[ch] / cnt) as f32;
                            let mdyx = (gyx[ch] / cnt) as f32;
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
