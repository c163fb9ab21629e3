//! What the batch-norm ops (`batch_norm2d` and the fused `batch_norm_relu` /
//! `batch_norm_add_relu`) share: the layer's parameters, sync batch-norm's channel reducer, the
//! normalisation constants with the running-statistics update, and the per-plane `dx` and
//! parameter-gradient steps of backward. One copy each, so the two ops cannot drift apart.
//!
//! The two ops sum their statistics in different orders (see [`Summation`]); each keeps its
//! own, so every result stays bit-for-bit what it was.

use super::common::Mode;
use crate::autodiff::{BackCtx, Tape, Var};
use crate::params::{ParamId, ParamStore};
use crate::tensor::Tensor;
use rayon::prelude::*;
use std::sync::{Arc, RwLock};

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

/// Sync batch-norm's one hook: replaces a buffer of per-channel f64 sums by their sums over
/// every process of a data-parallel run (see `dist`). While one is set, training-mode
/// batch-norm normalises with the statistics of the whole global batch and its backward uses
/// the whole batch's Σdy and Σdy·x̂.
pub type ChannelReducer = Arc<dyn Fn(&mut [f64]) + Send + Sync>;

static REDUCER: RwLock<Option<ChannelReducer>> = RwLock::new(None);

/// Sets (or, with `None`, clears) the process-wide [`ChannelReducer`]; returns the one it
/// replaces. Prefer [`ChannelReducerGuard`], which puts the previous one back when dropped.
pub(crate) fn set_channel_reducer(r: Option<ChannelReducer>) -> Option<ChannelReducer> {
    std::mem::replace(&mut *REDUCER.write().unwrap_or_else(|e| e.into_inner()), r)
}

pub(crate) fn channel_reducer() -> Option<ChannelReducer> {
    REDUCER.read().unwrap_or_else(|e| e.into_inner()).clone()
}

/// Installs a [`ChannelReducer`] for as long as the guard lives (a trainer holds it for its own
/// lifetime); dropping it restores whatever was installed before, usually none, so a finished
/// data-parallel run leaves no reducer behind for later work in the same process.
#[must_use = "the reducer is uninstalled as soon as the guard is dropped"]
pub struct ChannelReducerGuard {
    previous: Option<ChannelReducer>,
}

impl ChannelReducerGuard {
    pub fn install(r: ChannelReducer) -> ChannelReducerGuard {
        ChannelReducerGuard {
            previous: set_channel_reducer(Some(r)),
        }
    }
}

impl Drop for ChannelReducerGuard {
    fn drop(&mut self) {
        set_channel_reducer(self.previous.take());
    }
}

/// Whether a [`ChannelReducer`] is installed (tests and diagnostics).
pub fn channel_reducer_installed() -> bool {
    channel_reducer().is_some()
}

/// The channel reducer that applies to a batch-norm in `mode` (statistics are only shared
/// between processes in training).
fn reducer_for(mode: Mode) -> Option<ChannelReducer> {
    channel_reducer().filter(|_| mode == Mode::Train)
}

/// Training statistics over every process's batch: `sum(ch)` and `sq(ch, m)` are this
/// process's Σx and Σ(x−m)² for channel `ch`. Two reductions (the sums with the count, then
/// the centred squares), so the variance is as accurate as the single-process two-pass one.
/// Returns the mean, the biased variance and the global count.
fn reduced_stats(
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

/// An `[N, C, H·W]` activation, read one channel's planes at a time.
#[derive(Clone, Copy)]
struct Planes<'a> {
    x: &'a [f32],
    n: usize,
    c: usize,
    hw: usize,
}

impl<'a> Planes<'a> {
    /// Channel `ch`'s N planes, in image order.
    fn of(self, ch: usize) -> impl Iterator<Item = &'a [f32]> + Clone {
        (0..self.n).map(move |i| &self.x[(i * self.c + ch) * self.hw..][..self.hw])
    }
}

/// How an op adds up its per-channel statistics. The orders round differently, and each op's
/// results are pinned bit for bit, so both stay.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Summation {
    /// Every value added in f64 (`batch_norm2d`, the reference the fused ops are tested
    /// against); centred on the f64 mean.
    F64,
    /// f32 lanes over short chunks, chunk sums in f64 (the fused ops, several times faster);
    /// centred on the mean rounded to f32, then corrected for the rounding.
    Lanes,
}

impl Summation {
    /// Σx over channel `ch`.
    fn sum(self, planes: Planes<'_>, ch: usize) -> f64 {
        match self {
            Summation::F64 => planes.of(ch).flatten().map(|&v| v as f64).sum(),
            Summation::Lanes => planes.of(ch).map(plane_sum).sum(),
        }
    }

    /// Σ(x − m)² over channel `ch`.
    fn sq(self, planes: Planes<'_>, ch: usize, m: f32) -> f64 {
        match self {
            Summation::F64 => planes
                .of(ch)
                .flatten()
                .map(|&v| ((v - m) as f64).powi(2))
                .sum(),
            Summation::Lanes => planes.of(ch).map(|p| plane_sq(p, m)).sum(),
        }
    }

    /// This process's per-channel mean and biased variance (two passes, centred second pass).
    fn local_stats(self, planes: Planes<'_>) -> (Vec<f64>, Vec<f64>) {
        let count = (planes.n * planes.hw) as f64;
        (0..planes.c)
            .into_par_iter()
            .map(|ch| match self {
                Summation::F64 => {
                    let mut s = 0.0f64;
                    for p in planes.of(ch) {
                        s += p.iter().map(|&v| v as f64).sum::<f64>();
                    }
                    let m = s / count;
                    let mut q = 0.0f64;
                    for p in planes.of(ch) {
                        q += p
                            .iter()
                            .map(|&v| {
                                let d = v as f64 - m;
                                d * d
                            })
                            .sum::<f64>();
                    }
                    (m, q / count)
                }
                Summation::Lanes => {
                    let s: f64 = planes.of(ch).map(plane_sum).sum();
                    let m = s / count;
                    let mf = m as f32;
                    let q: f64 = planes.of(ch).map(|p| plane_sq(p, mf)).sum();
                    let dm = s / count - mf as f64;
                    (m, (q / count - dm * dm).max(0.0))
                }
            })
            .unzip()
    }
}

/// Per-channel `(mean, 1/σ)` a batch-norm normalises with, and the number of values per
/// channel they come from.
pub(crate) struct NormConstants {
    pub mean: Vec<f32>,
    pub invstd: Vec<f32>,
    pub count: usize,
}

/// The normalisation constants of the NCHW value `x` for `mode`, and the channel reducer they
/// were shared through (see [`reducer_for`]). In training mode they are the batch's (every
/// process's batch together with a reducer), summed as `summation` says, and the running
/// statistics are updated with momentum and the unbiased variance; in evaluation mode they are
/// the running statistics.
pub(crate) fn norm_constants(
    tape: &Tape,
    x: &Var,
    params: &mut ParamStore,
    p: &BatchNormParams,
    mode: Mode,
    summation: Summation,
) -> (Option<ChannelReducer>, NormConstants) {
    let reducer = reducer_for(mode);
    let k = batch_constants(
        params,
        tape.value(x).data(),
        tape.shape(x),
        p,
        mode,
        reducer.as_ref(),
        summation,
    );
    (reducer, k)
}

fn batch_constants(
    params: &mut ParamStore,
    x: &[f32],
    shape: &[usize],
    p: &BatchNormParams,
    mode: Mode,
    reducer: Option<&ChannelReducer>,
    summation: Summation,
) -> NormConstants {
    let (n, c, hw) = (shape[0], shape[1], shape[2] * shape[3]);
    match mode {
        Mode::Train => {
            let planes = Planes { x, n, c, hw };
            let (m, v, count) = match reducer {
                Some(r) => reduced_stats(
                    c,
                    n * hw,
                    r,
                    |ch| summation.sum(planes, ch),
                    |ch, m| summation.sq(planes, ch, m),
                ),
                None => {
                    let (m, v) = summation.local_stats(planes);
                    (m, v, n * hw)
                }
            };
            assert!(
                count > 1,
                "batch_norm2d: training mode needs more than one value per channel, got input {shape:?}"
            );
            update_running_stats(params, p, &m, &v, count);
            NormConstants {
                mean: m.iter().map(|&v| v as f32).collect(),
                invstd: v
                    .iter()
                    .map(|&v| (1.0 / (v + p.eps as f64).sqrt()) as f32)
                    .collect(),
                count,
            }
        }
        Mode::Eval => NormConstants {
            mean: params.get(p.running_mean).data().to_vec(),
            invstd: params
                .get(p.running_var)
                .data()
                .iter()
                .map(|&v| 1.0 / (v + p.eps).sqrt())
                .collect(),
            count: n * hw,
        },
    }
}

/// PyTorch's running-statistics update from a batch's mean and biased variance over `count`
/// values per channel.
fn update_running_stats(
    params: &mut ParamStore,
    p: &BatchNormParams,
    m: &[f64],
    v: &[f64],
    count: usize,
) {
    let mom = p.momentum as f64;
    let unbias = count as f64 / (count - 1) as f64;
    let rm = params.get_mut(p.running_mean).data_mut();
    for (r, &mi) in rm.iter_mut().zip(m) {
        *r = ((1.0 - mom) * *r as f64 + mom * mi) as f32;
    }
    let rv = params.get_mut(p.running_var).data_mut();
    for (r, &vi) in rv.iter_mut().zip(v) {
        *r = ((1.0 - mom) * *r as f64 + mom * vi * unbias) as f32;
    }
}

/// Checks a batch-norm input's shape against its layer; returns `(N, C, H·W)`.
pub(crate) fn check_input(s: &[usize], params: &ParamStore, p: &BatchNormParams) -> [usize; 3] {
    assert_eq!(s.len(), 4, "batch_norm2d: input must be NCHW, got {s:?}");
    assert_eq!(
        params.get(p.weight).shape(),
        &[s[1]],
        "batch_norm2d: weight must have one value per channel"
    );
    [s[0], s[1], s[2] * s[3]]
}

/// Per-channel `(γ/σ, β − μγ/σ)`: the forward pass is `x·scale + shift`.
pub(crate) fn scale_shift(
    params: &ParamStore,
    p: &BatchNormParams,
    k: &NormConstants,
) -> (Vec<f32>, Vec<f32>) {
    let gamma = params.get(p.weight).data();
    let beta = params.get(p.bias).data();
    let scale: Vec<f32> = (0..gamma.len())
        .map(|ch| gamma[ch] * k.invstd[ch])
        .collect();
    let shift: Vec<f32> = (0..gamma.len())
        .map(|ch| beta[ch] - k.mean[ch] * scale[ch])
        .collect();
    (scale, shift)
}

/// Everything backward needs to turn one plane's upstream gradient into `dx`.
pub(crate) struct DxConstants<'a> {
    pub gamma: &'a [f32],
    pub k: &'a NormConstants,
    /// Per-channel Σdy and Σdy·x̂ over the whole (global) batch.
    pub sums: (&'a [f64], &'a [f64]),
    pub mode: Mode,
}

impl<'a> DxConstants<'a> {
    /// `dx`'s constants for layer `p` (γ read from `params`), with the batch's per-channel
    /// sums `(Σdy, Σdy·x̂)`.
    pub fn new(
        params: &'a ParamStore,
        p: &BatchNormParams,
        k: &'a NormConstants,
        sums: (&'a [f64], &'a [f64]),
        mode: Mode,
    ) -> Self {
        DxConstants {
            gamma: params.get(p.weight).data(),
            k,
            sums,
            mode,
        }
    }

    /// `dx` in a new buffer, from `dy` and the saved input `x` (both NCHW, planes of `hw`).
    pub fn new_buffer(&self, dy: &Tensor, x: &[f32], hw: usize) -> Tensor {
        let mut dx = Tensor::zeros(dy.shape());
        dx.data_mut()
            .par_chunks_mut(hw)
            .zip(dy.data().par_chunks(hw))
            .enumerate()
            .for_each(|(plane, (dxp, dyp))| {
                self.plane(plane, dxp, Some(dyp), &x[plane * hw..][..hw])
            });
        dx
    }

    /// `dx` written over `dy` in its own buffer.
    pub fn in_place(&self, dy: &mut Tensor, x: &[f32], hw: usize) {
        dy.data_mut()
            .par_chunks_mut(hw)
            .enumerate()
            .for_each(|(plane, p)| self.plane(plane, p, None, &x[plane * hw..][..hw]));
    }

    /// Plane `plane` of `dx`: `k·(dy − mean(dy) − x̂·mean(dy·x̂))` in training, `k·dy` in
    /// evaluation, with `k = γ/σ`, `dy` in `dyp` or already in `out` (each element reads only
    /// its own `dy`, so it may be overwritten).
    fn plane(&self, plane: usize, out: &mut [f32], dyp: Option<&[f32]>, xp: &[f32]) {
        let c = self.gamma.len();
        let ch = plane % c;
        let (m, is) = (self.k.mean[ch], self.k.invstd[ch]);
        let kk = self.gamma[ch] * is;
        let cnt = self.k.count as f64;
        let train = self.mode == Mode::Train;
        let md = if train {
            (
                (self.sums.0[ch] / cnt) as f32,
                (self.sums.1[ch] / cnt) as f32,
            )
        } else {
            (0.0, 0.0)
        };
        dx_loop(out, dyp, xp, kk, (m, is), md, train);
    }
}

crate::simd::simd_fn!(
    /// One plane of batch-norm's `dx` (see [`DxConstants::plane`]).
    fn dx_loop(
        out: &mut [f32],
        dzp: Option<&[f32]>,
        xp: &[f32],
        kk: f32,
        ms: (f32, f32),
        md: (f32, f32),
        train: bool,
    ) -> () => dx_loop_body
);

#[inline(always)]
fn dx_loop_body(
    out: &mut [f32],
    dzp: Option<&[f32]>,
    xp: &[f32],
    kk: f32,
    (m, is): (f32, f32),
    (mdz, mdzx): (f32, f32),
    train: bool,
) {
    match (dzp, train) {
        (Some(dzp), true) => {
            for ((o, &d), &x) in out.iter_mut().zip(dzp).zip(xp) {
                *o = kk * (d - mdz - ((x - m) * is) * mdzx);
            }
        }
        (None, true) => {
            for (o, &x) in out.iter_mut().zip(xp) {
                *o = kk * (*o - mdz - ((x - m) * is) * mdzx);
            }
        }
        (Some(dzp), false) => {
            for (o, &d) in out.iter_mut().zip(dzp) {
                *o = kk * d;
            }
        }
        (None, false) => {
            for o in out.iter_mut() {
                *o *= kk;
            }
        }
    }
}

/// γ's and β's gradients, this process's `Σdy·x̂` and `Σdy` (they are reduced with the other
/// gradients), for the trainable ones.
pub(crate) fn write_param_grads(
    ctx: &mut BackCtx<'_>,
    p: &BatchNormParams,
    sdy: &[f64],
    sdyx: &[f64],
) {
    let c = sdy.len();
    if ctx.params.param(p.weight).trainable {
        let g: Vec<f32> = sdyx.iter().map(|&v| v as f32).collect();
        ctx.param_grads.accumulate_slice(p.weight, &[c], &g);
    }
    if ctx.params.param(p.bias).trainable {
        let g: Vec<f32> = sdy.iter().map(|&v| v as f32).collect();
        ctx.param_grads.accumulate_slice(p.bias, &[c], &g);
    }
}

crate::simd::simd_fn!(
    /// Σ of a plane in f64, fast: f32 lanes over short chunks (where f32 loses nothing that
    /// matters), chunk sums added in f64 (where a 256×341 plane in f32 would lose digits).
    fn plane_sum(v: &[f32]) -> f64 => plane_sum_body
);

#[inline(always)]
fn plane_sum_body(v: &[f32]) -> f64 {
    lane_sum(v, |x| x)
}

crate::simd::simd_fn!(
    /// Σ(v − m)² of a plane, summed as [`plane_sum`].
    fn plane_sq(v: &[f32], m: f32) -> f64 => plane_sq_body
);

#[inline(always)]
fn plane_sq_body(v: &[f32], m: f32) -> f64 {
    lane_sum(v, |x| {
        let d = x - m;
        d * d
    })
}

/// `Σ f(v)` in [`Summation::Lanes`]'s order: 16 f32 lanes over 256-value chunks, each chunk's
/// lanes and tail added in f32, the chunk sums in f64.
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f64 {
    const CHUNK: usize = 256;
    let mut total = 0.0f64;
    for c in v.chunks(CHUNK) {
        let mut lanes = [0.0f32; 16];
        let mut it = c.chunks_exact(16);
        for blk in it.by_ref() {
            for l in 0..16 {
                lanes[l] += f(blk[l]);
            }
        }
        let mut s: f32 = it.remainder().iter().map(|&x| f(x)).sum();
        s += lanes.iter().sum::<f32>();
        total += s as f64;
    }
    total
}
