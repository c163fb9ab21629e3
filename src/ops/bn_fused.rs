//! Batch-norm fused with what follows it in a ResNet: ReLU, or the residual add and ReLU.
//!
//! `batch_norm2d` → `add` → `relu` as three ops make three passes over the activation forward
//! and three backward, and allocate a buffer each time. Fused, forward is one statistics pass
//! and one output pass; backward is one pass for the per-channel sums and one for `dx`, working
//! in the gradient's own buffer where it can. Same semantics as the unfused chain (PyTorch's
//! batch-norm, ReLU's gradient 0 at 0), tested against it.
//!
//! The statistics, the `dx` step and the parameter gradients are `batch_norm2d`'s own
//! (`bn_core.rs`); what is fused here is the ReLU mask and the residual. Inference's folded
//! variants live in `bn_fold.rs` (re-exported here).

use super::bn_core::{
    check_input, norm_constants, reduce_sums, scale_shift, write_param_grads, BatchNormParams,
    ChannelReducer, DxConstants, NormConstants, Summation,
};
use super::common::Mode;
use crate::autodiff::{BackCtx, Tape, Var};
use crate::params::ParamStore;
use crate::tensor::Tensor;
use rayon::prelude::*;

pub use super::bn_fold::{conv_bn_eval, conv_bn_relu_maxpool_eval, ConvBn};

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
    let [_, c, hw] = check_input(&s, params, &p);
    if let Some(r) = &residual {
        assert_eq!(
            tape.shape(r),
            &s[..],
            "batch_norm_add_relu: residual must have the input's shape"
        );
    }
    let label = || shape_label(&s);
    let _t = crate::profile::scope(crate::profile::label("bn(+add)+relu forward", label));
    let (reducer, k) = norm_constants(tape, &x, params, &p, mode, Summation::Lanes);
    let (scale, shift) = scale_shift(params, &p, &k);
    let y = fused_forward(tape, &x, residual.as_ref(), hw, c, (&scale, &shift));
    drop(_t);
    let trainable = params.param(p.weight).trainable || params.param(p.bias).trainable;
    let back = TailBackward {
        s,
        p,
        mode,
        k,
        reducer,
        xid: x.id(),
        rid: residual.as_ref().map(|r| r.id()),
    };
    let mut inputs = vec![x];
    inputs.extend(residual);
    tape.record(
        y,
        inputs,
        &[back.xid, Tape::OUTPUT],
        trainable,
        move |dy, ctx| back.run(dy, ctx),
    )
}

/// `C x H x W at n N`, for profile labels.
fn shape_label(s: &[usize]) -> String {
    format!("{}x{}x{} at n {}", s[1], s[2], s[3], s[0])
}

/// The fused forward pass, `max(x·scale + shift (+ residual), 0)` per plane. The output goes
/// into the residual's buffer when nothing else needs it; otherwise into a fresh one that reads
/// the residual (cheaper than copying it first).
fn fused_forward(
    tape: &mut Tape,
    x: &Var,
    residual: Option<&Var>,
    hw: usize,
    c: usize,
    (scale, shift): (&[f32], &[f32]),
) -> Tensor {
    let (mut y, res_in_y) = match residual.map(|r| tape.try_take(r)) {
        Some(Some(t)) => (t, true),
        _ => (Tensor::zeros(tape.shape(x)), false),
    };
    let xv = tape.value(x).data();
    let rv = match (residual, res_in_y) {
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
            out_loop(yp, xp, scale[ch], shift[ch], res);
        });
    y
}

/// What the fused backward reads.
struct TailBackward {
    s: Vec<usize>,
    p: BatchNormParams,
    mode: Mode,
    k: NormConstants,
    reducer: Option<ChannelReducer>,
    xid: usize,
    rid: Option<usize>,
}

impl TailBackward {
    fn run(&self, mut dy: Tensor, ctx: &mut BackCtx<'_>) {
        let label = || shape_label(&self.s);
        let _t = crate::profile::scope(crate::profile::label("bn(+add)+relu backward", label));
        let (xid, hw) = (self.xid, self.s[2] * self.s[3]);
        let (sdz, sdzx) = self.mask_and_sum(&mut dy, ctx);
        let dz = dy;
        let needs_x = ctx.needs_grad(xid);
        let needs_r = self.rid.is_some_and(|r| ctx.needs_grad(r));
        // dx needs the sums over the whole (global) batch; the parameter gradients stay
        // local (they are reduced with the other gradients).
        let global = reduce_sums(self.reducer.as_ref(), &sdz, &sdzx);
        if needs_x {
            let (gz, gzx) = global.as_ref().map_or((&sdz, &sdzx), |(a, b)| (a, b));
            let xv = ctx.saved(xid).data();
            let dxc = DxConstants::new(ctx.params, &self.p, &self.k, (gz, gzx), self.mode);
            if needs_r {
                // dz also goes to the residual, so dx needs its own buffer.
                let dx = dxc.new_buffer(&dz, xv, hw);
                ctx.accumulate(xid, dx);
            } else {
                let mut buf = dz;
                dxc.in_place(&mut buf, xv, hw);
                ctx.accumulate(xid, buf);
                write_param_grads(ctx, &self.p, &sdz, &sdzx);
                return;
            }
        }
        write_param_grads(ctx, &self.p, &sdz, &sdzx);
        if let Some(rid) = self.rid.filter(|_| needs_r) {
            ctx.accumulate(rid, dz);
        }
    }

    /// ReLU's gradient in place (`dz = dy` where the output is positive, 0 at 0), in one pass
    /// per plane that also takes the plane's Σdz and Σdz·x̂; returns the per-channel sums,
    /// images added in order.
    fn mask_and_sum(&self, dy: &mut Tensor, ctx: &BackCtx<'_>) -> (Vec<f64>, Vec<f64>) {
        let (n, c, hw) = (self.s[0], self.s[1], self.s[2] * self.s[3]);
        let xv = ctx.saved(self.xid).data();
        let yv = ctx.output().data();
        let (mean, invstd) = (&self.k.mean, &self.k.invstd);
        let plane_sums: Vec<(f64, f64)> = dy
            .data_mut()
            .par_chunks_mut(hw)
            .enumerate()
            .map(|(plane, d)| {
                let ch = plane % c;
                let o = plane * hw;
                masked_sums(d, &yv[o..o + hw], &xv[o..o + hw], mean[ch], invstd[ch])
            })
            .collect();
        (0..c)
            .map(|ch| {
                (0..n).fold((0.0f64, 0.0f64), |(a, b), i| {
                    let (pa, pb) = plane_sums[i * c + ch];
                    (a + pa, b + pb)
                })
            })
            .unzip()
    }
}

crate::simd::simd_fn!(
    /// ReLU's mask applied to `dz` in place (zero where the output `y` is ≤ 0), returning
    /// `(Σdz, Σdz·x̂)` with `x̂ = (x − m)·is`: one pass, summed in `Summation::Lanes`'s order
    /// (f32 lanes over short chunks, chunk sums in f64).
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

/// Where the residual of [`out_loop`] comes from.
#[derive(Clone, Copy)]
enum Res<'a> {
    None,
    /// Already in the output buffer.
    InPlace,
    From(&'a [f32]),
}

crate::simd::simd_fn!(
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
