//! 2-D convolution without bias (ResNet's convolutions are all followed by batch-norm).
//!
//! Forward, backward-data and backward-weight are kernels in `lieposenet-kernels`; this file
//! wires them to the tape. Saves the input (backward-weight needs it); the weight is read from
//! the parameter store, which does not change during a step.

use crate::autodiff::{Tape, Var};
use crate::params::{ParamId, ParamStore};
use crate::tensor::Tensor;
use lieposenet_kernels::{self as k, Conv2dGeom};

/// Stride and padding per spatial dimension, `(height, width)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvCfg {
    pub stride: (usize, usize),
    pub padding: (usize, usize),
}

impl ConvCfg {
    pub fn new(stride: usize, padding: usize) -> ConvCfg {
        ConvCfg {
            stride: (stride, stride),
            padding: (padding, padding),
        }
    }
}

/// Geometry of `x` convolved with `w`, checking that the shapes fit.
pub fn geometry(xs: &[usize], ws: &[usize], cfg: ConvCfg) -> Conv2dGeom {
    assert_eq!(xs.len(), 4, "conv2d: input must be NCHW, got {xs:?}");
    assert_eq!(
        ws.len(),
        4,
        "conv2d: weight must be [Cout,Cin,kh,kw], got {ws:?}"
    );
    assert_eq!(
        xs[1], ws[1],
        "conv2d: input has {} channels, weight expects {}",
        xs[1], ws[1]
    );
    assert!(cfg.stride.0 > 0 && cfg.stride.1 > 0, "conv2d: stride 0");
    assert!(
        xs[2] + 2 * cfg.padding.0 >= ws[2] && xs[3] + 2 * cfg.padding.1 >= ws[3],
        "conv2d: kernel {:?} larger than padded input {:?}",
        &ws[2..],
        &xs[2..]
    );
    Conv2dGeom {
        n: xs[0],
        c_in: xs[1],
        h: xs[2],
        w: xs[3],
        c_out: ws[0],
        kh: ws[2],
        kw: ws[3],
        sh: cfg.stride.0,
        sw: cfg.stride.1,
        ph: cfg.padding.0,
        pw: cfg.padding.1,
    }
}

/// A convolution's shape for profile labels, e.g. `3x3/1 64->64 at 56x56`.
pub(crate) fn conv_label(g: &Conv2dGeom) -> String {
    format!(
        "{}x{}/{} {}->{} at {}x{}",
        g.kh, g.kw, g.sh, g.c_in, g.c_out, g.h, g.w
    )
}

/// y = conv2d(x, params\[w\]).
pub fn conv2d(tape: &mut Tape, params: &ParamStore, x: Var, w: ParamId, cfg: ConvCfg) -> Var {
    // Training changes the weights: inference's prepared copies would only hold memory.
    super::weight_cache::release_prepared();
    let weight = params.get(w);
    let g = geometry(tape.shape(&x), weight.shape(), cfg);
    let detail = move || conv_label(&g);
    let _t = crate::profile::scope(crate::profile::label("conv forward", detail));
    let mut y = Tensor::zeros(&[g.n, g.c_out, g.out_h(), g.out_w()]);
    k::conv2d_forward(&g, tape.value(&x).data(), weight.data(), y.data_mut());
    drop(_t);
    let trainable = params.param(w).trainable;
    let xid = x.id();
    tape.record(y, vec![x], &[xid], trainable, move |dy, ctx| {
        if ctx.needs_grad(xid) {
            let _t = crate::profile::scope(crate::profile::label("conv backward-data", detail));
            let mut dx = Tensor::zeros(&[g.n, g.c_in, g.h, g.w]);
            k::conv2d_backward_data(&g, dy.data(), ctx.params.get(w).data(), dx.data_mut());
            ctx.accumulate(xid, dx);
        }
        if trainable {
            let _t = crate::profile::scope(crate::profile::label("conv backward-weight", detail));
            let mut dw = Tensor::zeros(&[g.c_out, g.c_in, g.kh, g.kw]);
            k::conv2d_backward_weight(&g, ctx.saved(xid).data(), dy.data(), dw.data_mut());
            ctx.param_grads.accumulate(w, dw);
        }
    })
}
