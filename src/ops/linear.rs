//! Fully connected layer y = x·Wᵀ + b, W stored `[out, in]` as in PyTorch.

use crate::autodiff::{Tape, Var};
use crate::params::{ParamId, ParamStore};
use crate::tensor::Tensor;
use lieposenet_kernels::gemm::sgemm;

/// x `[B, in]` → `[B, out]`.
pub fn linear(tape: &mut Tape, params: &ParamStore, x: Var, w: ParamId, b: Option<ParamId>) -> Var {
    let xs = tape.shape(&x).to_vec();
    let ws = params.get(w).shape().to_vec();
    assert!(
        xs.len() == 2 && ws.len() == 2 && xs[1] == ws[1],
        "linear: input {xs:?} does not fit weight {ws:?}"
    );
    let (bsz, nin, nout) = (xs[0], xs[1], ws[0]);
    let mut y = Tensor::zeros(&[bsz, nout]);
    if let Some(b) = b {
        let bias = params.get(b);
        assert_eq!(bias.shape(), &[nout], "linear: bias shape");
        for row in y.data_mut().chunks_mut(nout) {
            row.copy_from_slice(bias.data());
        }
    }
    let beta = if b.is_some() { 1.0 } else { 0.0 };
    // y[B,out] = x[B,in] · Wᵀ ; Wᵀ read through strides.
    sgemm(
        bsz,
        nin,
        nout,
        1.0,
        tape.value(&x).data(),
        nin as isize,
        1,
        params.get(w).data(),
        1,
        nin as isize,
        beta,
        y.data_mut(),
        nout as isize,
        1,
    );
    let wt = params.param(w).trainable;
    let bt = b.map(|b| params.param(b).trainable).unwrap_or(false);
    let xid = x.id();
    tape.record(y, vec![x], &[xid], wt || bt, move |dy, ctx| {
        let _t = crate::profile::scope("linear backward");
        if ctx.needs_grad(xid) {
            let mut dx = Tensor::zeros(&[bsz, nin]);
            // dx[B,in] = dy[B,out] · W[out,in]
            sgemm(
                bsz,
                nout,
                nin,
                1.0,
                dy.data(),
                nout as isize,
                1,
                ctx.params.get(w).data(),
                nin as isize,
                1,
                0.0,
                dx.data_mut(),
                nin as isize,
                1,
            );
            ctx.accumulate(xid, dx);
        }
        if wt {
            let mut dw = Tensor::zeros(&[nout, nin]);
            // dW[out,in] = dyᵀ · x
            sgemm(
                nout,
                bsz,
                nin,
                1.0,
                dy.data(),
                1,
                nout as isize,
                ctx.saved(xid).data(),
                nin as isize,
                1,
                0.0,
                dw.data_mut(),
                nin as isize,
                1,
            );
            ctx.param_grads.accumulate(w, dw);
        }
        if let (Some(b), true) = (b, bt) {
            let mut db = vec![0.0f32; nout];
            for row in dy.data().chunks(nout) {
                for (a, v) in db.iter_mut().zip(row) {
                    *a += v;
                }
            }
            ctx.param_grads.accumulate(b, Tensor::from_vec(&[nout], db));
        }
    })
}
