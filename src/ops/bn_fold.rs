//! Inference's batch-norm folded into the convolution before it ([`conv_bn_eval`], and
//! [`conv_bn_relu_maxpool_eval`] for the ResNet stem): weights scaled by γ/σ as the kernels
//! pack them, a bias per output channel, and the bias, residual and ReLU applied in one pass
//! over the convolution's output. The packed weights are kept in [`super::weight_cache`].

use super::bn_core::BatchNormParams;
use super::conv2d::{conv_label, geometry, ConvCfg};
use super::pool::pool_geometry;
use super::weight_cache::prepared;
use crate::autodiff::{Tape, Var};
use crate::params::{ParamId, ParamStore};
use crate::tensor::Tensor;
use lieposenet_kernels as k;
use rayon::prelude::*;

/// A convolution (without bias) and the batch-norm that follows it, to be folded together.
#[derive(Clone, Copy, Debug)]
pub struct ConvBn {
    /// The convolution's weight `[C_out, C_in, kh, kw]`.
    pub w: ParamId,
    pub cfg: ConvCfg,
    pub bn: BatchNormParams,
}

/// Inference only: `relu?(bn(conv(x, w)) + residual?)` with the batch-norm folded into the
/// convolution — weight `w·γ/σ` and bias `β − μγ/σ` per output channel, from the running
/// statistics — and bias, residual and ReLU applied in one pass over the convolution's output.
pub fn conv_bn_eval(
    tape: &mut Tape,
    params: &ParamStore,
    x: Var,
    conv_bn: ConvBn,
    residual: Option<Var>,
    relu: bool,
) -> Var {
    let (mut y, bias) = folded_conv(tape, params, &x, &conv_bn);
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
    record_inference(tape, y, inputs)
}

/// Puts an inference-only result on the tape (these ops refuse recording tapes).
fn record_inference(tape: &mut Tape, y: Tensor, inputs: Vec<Var>) -> Var {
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
pub fn conv_bn_relu_maxpool_eval(
    tape: &mut Tape,
    params: &ParamStore,
    x: Var,
    conv_bn: ConvBn,
    (kernel, stride, padding): (usize, usize, usize),
) -> Var {
    let (y, bias) = folded_conv(tape, params, &x, &conv_bn);
    let g = pool_geometry(y.shape(), kernel, stride, padding);
    let _t = crate::profile::scope("inference: max-pool, bias+relu");
    let mut out = Tensor::zeros(&[g.n, g.c, g.out_h(), g.out_w()]);
    k::maxpool2d_forward_values(&g, y.data(), out.data_mut());
    drop(y);
    let ohw = g.out_h() * g.out_w();
    out.data_mut()
        .par_chunks_mut(ohw)
        .enumerate()
        .for_each(|(plane, yp)| bias_relu(yp, bias[plane % g.c], true));
    record_inference(tape, out, vec![x])
}

/// The convolution of [`conv_bn_eval`] with the batch-norm's scale folded into its weights,
/// and the folded bias per output channel (not yet applied).
fn folded_conv(tape: &Tape, params: &ParamStore, x: &Var, conv_bn: &ConvBn) -> (Tensor, Vec<f32>) {
    let ConvBn { w, cfg, bn } = *conv_bn;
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
    let _t_conv =
        crate::profile::scope(crate::profile::label("inference: conv", || conv_label(&g)));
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
