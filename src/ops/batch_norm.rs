//! Batch normalisation over (N, H, W) per channel, with PyTorch's semantics: training mode
//! normalises with the biased batch variance and updates the running statistics with momentum
//! 0.1 and the unbiased variance; evaluation mode uses the running statistics.
//!
//! Saves its input (not the normalised x̂): the next op (ReLU) overwrites the output in place,
//! and x̂ is recomputed from x, the mean and 1/σ in backward.

use super::bn_core::{
    check_input, norm_constants, reduce_sums, scale_shift, write_param_grads, DxConstants,
    NormConstants, Summation,
};
use super::common::Mode;
use crate::autodiff::{BackCtx, Tape, Var};
use crate::params::ParamStore;
use crate::tensor::Tensor;
use rayon::prelude::*;

pub use super::bn_core::{BatchNormParams, ChannelReducer, ChannelReducerGuard};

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
    let [_, c, hw] = check_input(&s, params, &p);
    let (reducer, k) = norm_constants(tape, &x, params, &p, mode, Summation::F64);
    let (scale, shift) = scale_shift(params, &p, &k);
    let mut y = Tensor::zeros(&s);
    y.data_mut()
        .par_chunks_mut(hw)
        .zip(tape.value(&x).data().par_chunks(hw))
        .enumerate()
        .for_each(|(plane, (yp, xp))| {
            let (a, b) = (scale[plane % c], shift[plane % c]);
            for (o, &v) in yp.iter_mut().zip(xp) {
                *o = v * a + b;
            }
        });
    let trainable = params.param(p.weight).trainable || params.param(p.bias).trainable;
    let back = Backward {
        s,
        p,
        mode,
        k,
        reducer,
        xid: x.id(),
    };
    tape.record(y, vec![x], &[back.xid], trainable, move |dy, ctx| {
        back.run(&dy, ctx)
    })
}

/// What `batch_norm2d`'s backward reads.
struct Backward {
    s: Vec<usize>,
    p: BatchNormParams,
    mode: Mode,
    k: NormConstants,
    reducer: Option<ChannelReducer>,
    xid: usize,
}

impl Backward {
    fn run(&self, dy: &Tensor, ctx: &mut BackCtx<'_>) {
        let xid = self.xid;
        let (sdy, sdyx) = self.sums(ctx.saved(xid).data(), dy.data());
        // dx needs the sums over the whole (global) batch; the parameter gradients stay local
        // (they are reduced with the other gradients).
        let global = reduce_sums(self.reducer.as_ref(), &sdy, &sdyx);
        if ctx.needs_grad(xid) {
            let (gy, gyx) = global.as_ref().map_or((&sdy, &sdyx), |(a, b)| (a, b));
            let xv = ctx.saved(xid).data();
            let hw = self.s[2] * self.s[3];
            let dxc = DxConstants::new(ctx.params, &self.p, &self.k, (gy, gyx), self.mode);
            let dx = dxc.new_buffer(dy, xv, hw);
            ctx.accumulate(xid, dx);
        }
        write_param_grads(ctx, &self.p, &sdy, &sdyx);
    }

    /// Per-channel Σdy and Σdy·x̂ of this process's batch, every value added in f64.
    fn sums(&self, xv: &[f32], dyv: &[f32]) -> (Vec<f64>, Vec<f64>) {
        let (n, c, hw) = (self.s[0], self.s[1], self.s[2] * self.s[3]);
        let (mean, invstd) = (&self.k.mean, &self.k.invstd);
        (0..c)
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
            .unzip()
    }
}
