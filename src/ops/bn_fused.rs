//! Batch-norm fused with what follows it in a ResNet: ReLU, or the residual add and ReLU.
//!
//! `batch_norm2d` → `add` → `relu` as three ops make three passes over the activation forward
//! and three backward, and allocate a buffer each time. Fused, forward is one statistics pass
//! and one output pass; backward is one pass for the per-channel sums and one for `dx`, working
//! in the gradient's own buffer where it can. Same semantics as the unfused chain (PyTorch's
//! batch-norm, ReLU's gradient 0 at 0), tested against it.
//!
//! Inference also gets [`conv_bn_eval`]: the batch-norm folded into the convolution's weights and
//! a bias, with the bias, residual and ReLU applied in one pass over the convolution's output.

use super::batch_norm::{channel_reducer, reduce_sums, reduced_stats, BatchNormParams};
use super::common::Mode;
use super::conv2d::{geometry, ConvCfg};
use super::weight_cache::prepared;
use crate::autodiff::{Tape, Var};
use crate::params::{ParamId, ParamStore};
use crate::tensor::Tensor;
use lieposenet_kernels as k;
use rayon::prelude::*;

/// Sum of a slice in f64, fast: f32 lanes over short chunks (where f32 loses nothing that
/// matters), chunk sums added in f64 (where a 256×341 plane in f32 would lose digits).
#[inline]
fn sum_f64<F: Fn(usize, f32) -> f32>(v: &[f32], f: F) -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2<F: Fn(usize, f32) -> f32>(v: &[f32], f: F) -> f64 {
            sum_f64_body(v, f)
        }
        if k::micro::simd_ok() {
            // SAFETY: as in `crate::simd_fn!`.
            return unsafe { avx2(v, f) };
        }
    }
    sum_f64_body(v, f)
}

#[inline(always)]
fn sum_f64_body(v: &[f32], f: impl Fn(usize, f32) -> f32) -> f64 {
    const CHUNK: usize = 256;
    let mut total = 0.0f64;
    for (ci, c) in v.chunks(CHUNK).enumerate() {
        let base = ci * CHUNK;
        let mut lanes = [0.0f32; 16];
        let mut it = c.chunks_exact(16);
        for (bi, blk) in it.by_ref().enumerate() {
            for l in 0..16 {
                lanes[l] += f(base + bi * 16 + l, blk[l]);
            }
        }
        let tail_base = base + (c.len() / 16) * 16;
        let mut s: f32 = it
            .remainder()
            .iter()
            .enumerate()
            .map(|(i, &x)| f(tail_base + i, x))
            .sum();
        s += lanes.iter().sum::<f32>();
        total += s as f64;
    }
    total
}

simd_fn!(
    /// ReLU's mask applied to `dz` in place (zero where the output `y` is ≤ 0), returning
    /// `(Σdz, Σdz·x̂)` with `x̂ = (x − m)·is`: one pass, summed like [`sum_f64`] (f32 lanes
    /// over short chunks, chunk sums in f64).
    fn masked_sums(dz: &mut [f32], y: &[f32], x: &[f32], m: f32, is: f32) -> (f64, f64)
        => masked_sums_body
);

#[inline(always)]
fn masked_sums_body(dz: &mut [f32], y: &[f32], x: &[f32], m: f32, is: f32) -> (f64, f64) {
    const CHUNK: usize = 256;
    let (mut ta, mut tb) = (0.0f64, 0.0f64);
    for ((dc, yc), xc) in dz
        .chunks_mut(CHUNK)
        .zip(y.chunks(CHUNK))
        .zip(x.chunks(CHUNK))
    {
        let (mut la, mut lb) = ([0.0f32; 16], [0.0f32; 16]);
        let mut di = dc.chunks_exact_mut(16);
        let (mut yi, mut xi) = (yc.chunks_exact(16), xc.chunks_exact(16));
        for ((d, y), x) in (&mut di).zip(&mut yi).zip(&mut xi) {
            for l in 0..16 {
                let v = if y[l] <= 0.0 { 0.0 } else { d[l] };
                d[l] = v;
                la[l] += v;
                lb[l] += v * ((x[l] - m) * is);
            }
        }
        let (mut sa, mut sb) = (0.0f32, 0.0f32);
        for ((d, &y), &x) in di
            .into_remainder()
            .iter_mut()
            .zip(yi.remainder())
            .zip(xi.remainder())
        {
            let v = if y <= 0.0 { 0.0 } else { *d };
            *d = v;
            sa += v;
            sb += v * ((x - m) * is);
        }
        sa += la.iter().sum::<f32>();
        sb += lb.iter().sum::<f32>();
        ta += sa as f64;
        tb += sb as f64;
    }
    (ta, tb)
}

/// Per-channel mean and biased variance (two passes, centred second pass).
fn channel_stats(x: &[f32], n: usize, c: usize, hw: usize) -> (Vec<f64>, Vec<f64>) {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            let planes = (0..n).map(|i| &x[(i * c + ch) * hw..][..hw]);
            let s: f64 = planes.clone().map(|p| sum_f64(p, |_, v| v)).sum();
            let m = s / (n * hw) as f64;
            let mf = m as f32;
            let q: f64 = planes
                .map(|p| {
                    sum_f64(p, |_, v| {
                        let d = v - mf;
                        d * d
                    })
                })
                .sum();
            // The centring used the rounded mean; correct the variance for it exactly.
            let dm = s / (n * hw) as f64 - mf as f64;
            (m, (q / (n * hw) as f64 - dm * dm).max(0.0))
        })
        .unzip()
}

/// Normalisation constants for `mode`: `(mean, 1/σ)` per channel, and the number of values per
/// channel they were computed from. In training mode this also updates the running
/// statistics, exactly as `batch_norm2d` does; with a channel reducer set (sync batch-norm) the
/// statistics and the count are those of every process's batch together.
fn norm_constants(
    params: &mut ParamStore,
    x: &[f32],
    shape: &[usize],
    p: &BatchNormParams,
    mode: Mode,
) -> (Vec<f32>, Vec<f32>, usize) {
    let (n, c, hw) = (shape[0], shape[1], shape[2] * shape[3]);
    let mut count = n * hw;
    let (mean, invstd) = match mode {
        Mode::Train => {
            let (m, v) = match channel_reducer() {
                Some(r) => {
                    let planes = |ch: usize| (0..n).map(move |i| &x[(i * c + ch) * hw..][..hw]);
                    let (m, v, total) = reduced_stats(
                        c,
                        count,
                        &r,
                        |ch| planes(ch).map(|p| sum_f64(p, |_, v| v)).sum(),
                        |ch, m| {
                            planes(ch)
                                .map(|p| {
                                    sum_f64(p, |_, v| {
                                        let d = v - m;
                                        d * d
                                    })
                                })
                                .sum()
                        },
                    );
                    count = total;
                    (m, v)
                }
                None => channel_stats(x, n, c, hw),
            };
            assert!(
                count > 1,
                "batch_norm2d: training mode needs more than one value per channel, got input {shape:?}"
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
    (mean, invstd, count)
}

/// relu(batch_norm2d(x)).
pub fn batch_norm_relu(
    tape: &mut Tape,
    params: &mut ParamStore,
    x: Var,
    p: BatchNormParams,
    mode: Mode,
) -> Var {
    bn_tail(tape, params, x, None, p, mode)
}

/// relu(batch_norm2d(x) + residual), the end of a ResNet BasicBlock.
pub fn batch_norm_add_relu(
    tape: &mut Tape,
    params: &mut ParamStore,
    x: Var,
    residual: Var,
    p: BatchNormParams,
    mode: Mode,
) -> Var {
    bn_tail(tape, params, x, Some(residual), p, mode)
}

fn bn_tail(
    tape: &mut Tape,
    params: &mut ParamStore,
    x: Var,
    residual: Option<Var>,
    p: BatchNormParams,
    mode: Mode,
) -> Var {
    let s = tape.shape(&x).to_vec();
    assert_eq!(s.len(), 4, "batch_norm2d: input must be NCHW, got {s:?}");
    if let Some(r) = &residual {
        assert_eq!(
            tape.shape(r),
            &s[..],
            "batch_norm_add_relu: residual must have the input's shape"
        );
    }
    let (n, c, hw) = (s[0], s[1], s[2] * s[3]);
    let (sh, sw) = (s[2], s[3]);
    let shape = move || format!("{c}x{sh}x{sw} at n {n}");
    let _t = crate::profile::scope(crate::profile::label("bn(+add)+relu forward", shape));
    assert_eq!(
        params.get(p.weight).shape(),
        &[c],
        "batch_norm2d: weight must have one value per channel"
    );
    let (mean, invstd, count) = norm_constants(params, tape.value(&x).data(), &s, &p, mode);
    let reducer = channel_reducer().filter(|_| mode == Mode::Train);
    let gamma = params.get(p.weight).data();
    let beta = params.get(p.bias).data();
    let scale: Vec<f32> = (0..c).map(|ch| gamma[ch] * invstd[ch]).collect();
    let shift: Vec<f32> = (0..c).map(|ch| beta[ch] - mean[ch] * scale[ch]).collect();
    // The output goes into the residual's buffer when nothing else needs it; otherwise into a
    // fresh one that reads the residual (cheaper than copying it first).
    let (mut y, res_in_y) = match residual.as_ref().map(|r| tape.try_take(r)) {
        Some(Some(t)) => (t, true),
        _ => (Tensor::zeros(&s), false),
    };
    {
        let xv = tape.value(&x).data();
        let rv = match (&residual, res_in_y) {
            (Some(r), false) => Some(tape.value(r).data()),
            _ => None,
        };
        y.data_mut()
            .par_chunks_mut(hw)
            .zip(xv.par_chunks(hw))
            .enumerate()
            .for_each(|(plane, (yp, xp))| {
                let ch = plane % c;
                let res = match (res_in_y, rv) {
                    (true, _) => Res::InPlace,
                    (false, Some(rv)) => Res::From(&rv[plane * hw..][..hw]),
                    (false, None) => Res::None,
                };
                let (a, b) = (scale[ch], shift[ch]);
                out_loop(yp, xp, a, b, res);
            });
    }
    drop(_t);
    let trainable = params.param(p.weight).trainable || params.param(p.bias).trainable;
    let xid = x.id();
    let rid = residual.as_ref().map(|r| r.id());
    let mut inputs = vec![x];
    inputs.extend(residual);
    tape.record(
        y,
        inputs,
        &[xid, Tape::OUTPUT],
        trainable,
        move |mut dy, ctx| {
            let _t = crate::profile::scope(crate::profile::label("bn(+add)+relu backward", shape));
            // One pass per plane: dz = dy where the output is positive (ReLU's gradient, 0 at
            // 0), in place, and the plane's Σdz and Σdz·x̂.
            let xv = ctx.saved(xid).data();
            let plane_sums: Vec<(f64, f64)> = {
                let yv = ctx.output().data();
                dy.data_mut()
                    .par_chunks_mut(hw)
                    .enumerate()
                    .map(|(plane, d)| {
                        let ch = plane % c;
                        let o = plane * hw;
                        masked_sums(d, &yv[o..o + hw], &xv[o..o + hw], mean[ch], invstd[ch])
                    })
                    .collect()
            };
            let dz = dy;
            let dzv = dz.data();
            // Per-channel Σdz and Σdz·x̂, images added in order.
            let (sdz, sdzx): (Vec<f64>, Vec<f64>) = (0..c)
                .map(|ch| {
                    (0..n).fold((0.0f64, 0.0f64), |(a, b), i| {
                        let (pa, pb) = plane_sums[i * c + ch];
                        (a + pa, b + pb)
                    })
                })
                .unzip();
            let needs_x = ctx.needs_grad(xid);
            let needs_r = rid.is_some_and(|r| ctx.needs_grad(r));
            // dx needs the sums over the whole (global) batch; the parameter gradients stay
            // local (they are reduced with the other gradients).
            let global = reduce_sums(reducer.as_ref(), &sdz, &sdzx);
            if needs_x {
                let (gz, gzx) = global.as_ref().map_or((&sdz, &sdzx), |(a, b)| (a, b));
                let gamma = ctx.params.get(p.weight).data();
                let cnt = count as f64;
                // dx = k·(dz − mean(dz) − x̂·mean(dz·x̂)) in training, k·dz in eval, with
                // k = γ/σ; each element reads only its own dz, so dz may be overwritten.
                let dx_plane = |plane: usize, out: &mut [f32], dzp: Option<&[f32]>| {
                    let ch = plane % c;
                    let kk = gamma[ch] * invstd[ch];
                    let xp = &xv[plane * hw..][..hw];
                    let (m, is) = (mean[ch], invstd[ch]);
                    let (mdz, mdzx) = match mode {
                        Mode::Train => ((gz[ch] / cnt) as f32, (gzx[ch] / cnt) as f32),
                        Mode::Eval => (0.0, 0.0),
                    };
                    let train = mode == Mode::Train;
                    dx_loop(out, dzp, xp, kk, (m, is), (mdz, mdzx), train);
                };
                if needs_r {
                    // dz also goes to the residual, so dx needs its own buffer.
                    let mut dx = Tensor::zeros(&s);
                    dx.data_mut()
                        .par_chunks_mut(hw)
                        .zip(dzv.par_chunks(hw))
                        .enumerate()
                        .for_each(|(plane, (dxp, dzp))| dx_plane(plane, dxp, Some(dzp)));
                    ctx.accumulate(xid, dx);
                } else {
                    let mut buf = dz;
                    buf.data_mut()
                        .par_chunks_mut(hw)
                        .enumerate()
                        .for_each(|(plane, p)| dx_plane(plane, p, None));
                    ctx.accumulate(xid, buf);
                    write_param_grads(ctx, &p, c, &sdz, &sdzx);
                    return;
                }
            }
            write_param_grads(ctx, &p, c, &sdz, &sdzx);
            if needs_r {
                ctx.accumulate(rid.expect("residual id"), dz);
            }
        },
    )
}

/// Where the residual of [`out_loop`] comes from.
#[derive(Clone, Copy)]
enum Res<'a> {
    None,
    /// Already in the output buffer.
    InPlace,
    From(&'a [f32]),
}

simd_fn!(
    /// One plane of the fused forward: `y = max(x·a + b (+ residual), 0)`.
    fn out_loop(yp: &mut [f32], xp: &[f32], a: f32, b: f32, res: Res<'_>) -> () => out_loop_body
);

#[inline(always)]
fn out_loop_body(yp: &mut [f32], xp: &[f32], a: f32, b: f32, res: Res<'_>) {
    match res {
        Res::InPlace => {
            for (o, &v) in yp.iter_mut().zip(xp) {
                *o = (v * a + b + *o).max(0.0);
            }
        }
        Res::From(rp) => {
            for ((o, &v), &r) in yp.iter_mut().zip(xp).zip(rp) {
                *o = (v * a + b + r).max(0.0);
            }
        }
        Res::None => {
            for (o, &v) in yp.iter_mut().zip(xp) {
                *o = (v * a + b).max(0.0);
            }
        }
    }
}

simd_fn!(
    /// One plane of batch-norm's `dx` (see `bn_tail`): `out = k·(dz − mdz − x̂·mdzx)` in training,
/// `k·dz` in eval, with `dz` in `dzp` or already in `out`.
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

fn write_param_grads(
    ctx: &mut crate::autodiff::BackCtx<'_>,
    p: &BatchNormParams,
    c: usize,
    sdz: &[f64],
    sdzx: &[f64],
) {
    if ctx.params.param(p.weight).trainable {
        let g: Vec<f32> = sdzx.iter().map(|&v| v as f32).collect();
        ctx.param_grads.accumulate_slice(p.weight, &[c], &g);
    }
    if ctx.params.param(p.bias).trainable {
        let g: Vec<f32> = sdz.iter().map(|&v| v as f32).collect();
        ctx.param_grads.accumulate_slice(p.bias, &[c], &g);
    }
}

/// Inference only: `relu?(bn(conv(x, w)) + residual?)` with the batch-norm folded into the
/// convolution — weight `w·γ/σ` and bias `β − μγ/σ` per output channel, from the running
/// statistics — and bias, residual and ReLU applied in one pass over the convolution's output.
#[allow(clippy::too_many_arguments)]
pub fn conv_bn_eval(
    tape: &mut Tape,
    params: &ParamStore,
    x: Var,
    w: ParamId,
    cfg: ConvCfg,
    bn: &BatchNormParams,
    residual: Option<Var>,
    relu: bool,
) -> Var {
    let (mut y, bias) = folded_conv(tape, params, &x, w, cfg, bn);
    let c_out = bias.len();
    let hw = y.shape()[2] * y.shape()[3];
    let _t = crate::profile::scope("inference: bias+residual+relu");
    {
        let r = residual.as_ref().map(|r| tape.value(r).data());
        y.data_mut()
            .par_chunks_mut(hw)
            .enumerate()
            .for_each(|(plane, yp)| {
                let b = bias[plane % c_out];
                match r {
                    Some(r) => {
                        let rp = &r[plane * hw..][..hw];
                        for (o, &rv) in yp.iter_mut().zip(rp) {
                            let v = *o + b + rv;
                            *o = if relu { v.max(0.0) } else { v };
                        }
                    }
                    None => bias_relu(yp, b, relu),
                }
            });
    }
    let mut inputs = vec![x];
    inputs.extend(residual);
    tape.record(y, inputs, &[], false, |_, _| {
        unreachable!("inference tapes run no backward")
    })
}

/// `v + b`, then ReLU if asked, in place.
fn bias_relu(v: &mut [f32], b: f32, relu: bool) {
    for o in v.iter_mut() {
        let s = *o + b;
        *o = if relu { s.max(0.0) } else { s };
    }
}

/// Inference only: the ResNet stem, `maxpool(relu(bn(conv(x, w))))` with the batch-norm
/// folded as in [`conv_bn_eval`], pooled before the bias and ReLU: both are monotone and the
/// bias is constant over a plane, so `max(relu(v + b)) = relu(max(v) + b)` holds exactly
/// (rounding is monotone too), and the bias-and-ReLU pass runs over the pooled quarter of the
/// output. The pool keeps no winners (no backward).
#[allow(clippy::too_many_arguments)]
pub fn conv_bn_relu_maxpool_eval(
    tape: &mut Tape,
    params: &ParamStore,
    x: Var,
    w: ParamId,
    cfg: ConvCfg,
    bn: &BatchNormParams,
    (kernel, stride, padding): (usize, usize, usize),
) -> Var {
    let (y, bias) = folded_conv(tape, params, &x, w, cfg, bn);
    let s = y.shape();
    let g = k::Pool2dGeom {
        n: s[0],
        c: s[1],
        h: s[2],
        w: s[3],
        k: kernel,
        s: stride,
        p: padding,
    };
    assert!(
        padding * 2 <= kernel,
        "max_pool2d: padding must be at most half the kernel"
    );
    let _t = crate::profile::scope("inference: max-pool, bias+relu");
    let mut out = Tensor::zeros(&[g.n, g.c, g.out_h(), g.out_w()]);
    k::maxpool2d_forward_values(&g, y.data(), out.data_mut());
    drop(y);
    let ohw = g.out_h() * g.out_w();
    out.data_mut()
        .par_chunks_mut(ohw)
        .enumerate()
        .for_each(|(plane, yp)| bias_relu(yp, bias[plane % g.c], true));
    tape.record(out, vec![x], &[], false, |_, _| {
        unreachable!("inference tapes run no backward")
    })
}

/// The convolution of [`conv_bn_eval`] with the batch-norm's scale folded into its weights,
/// and the folded bias per output channel (not yet applied).
fn folded_conv(
    tape: &Tape,
    params: &ParamStore,
    x: &Var,
    w: ParamId,
    cfg: ConvCfg,
    bn: &BatchNormParams,
) -> (Tensor, Vec<f32>) {
    assert!(
        !tape.is_recording(),
        "conv_bn_eval folds batch-norm for inference only"
    );
    let weight = params.get(w);
    let g = geometry(tape.shape(x), weight.shape(), cfg);
    let t_fold = crate::profile::scope("inference: fold bn into weights");
    let gamma = params.get(bn.weight).data();
    let beta = params.get(bn.bias).data();
    let rm = params.get(bn.running_mean).data();
    let rv = params.get(bn.running_var).data();
    let scale: Vec<f32> = (0..g.c_out)
        .map(|o| gamma[o] / (rv[o] + bn.eps).sqrt())
        .collect();
    let bias: Vec<f32> = (0..g.c_out).map(|o| beta[o] - rm[o] * scale[o]).collect();
    drop(t_fold);
    let _t_conv = crate::profile::scope(crate::profile::label("inference: conv", || {
        format!(
            "{}x{}/{} {}->{} at {}x{}",
            g.kh, g.kw, g.sh, g.c_in, g.c_out, g.h, g.w
        )
    }));
    let mut y = Tensor::zeros(&[g.n, g.c_out, g.out_h(), g.out_w()]);
    // The scale is applied as the kernels pack the weights: no scaled copy is written. Packed
    // once per state of the parameters and reused by every later batch.
    match prepared(params, w, &g, || {
        k::PreparedConv::new(&g, weight.data(), &scale)
    }) {
        Some(p) => k::conv2d_forward_prepared(&g, &p, tape.value(x).data(), y.data_mut()),
        None => k::conv2d_forward_scaled(
            &g,
            tape.value(x).data(),
            weight.data(),
            &scale,
            y.data_mut(),
        ),
    }
    (y, bias)
}

/// `relu(x)` written as `max(x, 0)` maps NaN to 0; the unfused ReLU (`if x > 0 { x } else { 0 }`)
/// does too, so both agree on every input. Kept as a test of that claim.
#[cfg(test)]
mod tests {
    #[test]
    fn max_zero_matches_relu_rule() {
        for v in [
            f32::NAN,
            -0.0,
            0.0,
            -1.0,
            2.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ] {
            let a = v.max(0.0);
            let b = if v > 0.0 { v } else { 0.0 };
            assert!(a == b || (a.is_nan() && b.is_nan()), "{v}: {a} vs {b}");
        }
    }
}
