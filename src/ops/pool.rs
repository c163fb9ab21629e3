//! Max-pooling (with PyTorch's tie rule: the first maximum in the window wins) and global
//! average pooling.

use crate::autodiff::{Tape, Var};
use crate::tensor::Tensor;
use lieposenet_kernels::{self as k, Pool2dGeom};

/// Max-pool with a square `kernel`, `stride` and `padding` (ResNet: 3, 2, 1).
pub fn max_pool2d(tape: &mut Tape, x: Var, kernel: usize, stride: usize, padding: usize) -> Var {
    let s = tape.shape(&x).to_vec();
    let g = pool_geometry(&s, kernel, stride, padding);
    let _t = crate::profile::scope("max-pool forward");
    let mut y = Tensor::zeros(&[g.n, g.c, g.out_h(), g.out_w()]);
    let mut arg = vec![0u32; y.len()];
    let _t2 = crate::profile::scope("max-pool forward kernel");
    k::maxpool2d_forward(&g, tape.value(&x).data(), y.data_mut(), &mut arg);
    drop(_t);
    let xid = x.id();
    tape.record(y, vec![x], &[], false, move |dy, ctx| {
        if ctx.needs_grad(xid) {
            let _t = crate::profile::scope("max-pool backward");
            let mut dx = Tensor::zeros(&s);
            k::maxpool2d_backward(&g, dy.data(), &arg, dx.data_mut());
            ctx.accumulate(xid, dx);
        }
    })
}

/// Geometry of a max-pool over an NCHW input `s`, checking that it fits.
pub(crate) fn pool_geometry(
    s: &[usize],
    kernel: usize,
    stride: usize,
    padding: usize,
) -> Pool2dGeom {
    assert_eq!(s.len(), 4, "max_pool2d: input must be NCHW, got {s:?}");
    assert!(
        padding * 2 <= kernel,
        "max_pool2d: padding must be at most half the kernel"
    );
    Pool2dGeom {
        n: s[0],
        c: s[1],
        h: s[2],
        w: s[3],
        k: kernel,
        s: stride,
        p: padding,
    }
}

/// Mean over H and W: `[N, C, H, W]` → `[N, C]` (pool and flatten in one).
pub fn global_avg_pool(tape: &mut Tape, x: Var) -> Var {
    let s = tape.shape(&x).to_vec();
    assert_eq!(s.len(), 4, "global_avg_pool: input must be NCHW, got {s:?}");
    let (n, c, hw) = (s[0], s[1], s[2] * s[3]);
    let mut y = Tensor::zeros(&[n, c]);
    k::global_avgpool_forward(n, c, hw, tape.value(&x).data(), y.data_mut());
    let xid = x.id();
    tape.record(y, vec![x], &[], false, move |dy, ctx| {
        if ctx.needs_grad(xid) {
            let mut dx = Tensor::zeros(&s);
            k::global_avgpool_backward(n, c, hw, dy.data(), dx.data_mut());
            ctx.accumulate(xid, dx);
        }
    })
}
