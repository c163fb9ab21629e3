//! Shape and reduction ops: flatten, sum, mean.

use crate::autodiff::{Tape, Var};
use crate::tensor::Tensor;

/// `[N, ...]` → `[N, prod(...)]`.
pub fn flatten(tape: &mut Tape, x: Var) -> Var {
    let s = tape.shape(&x).to_vec();
    assert!(!s.is_empty(), "flatten: scalar input");
    let rest: usize = s[1..].iter().product();
    let v = tape
        .take_or_clone(&x)
        .reshape(&[s[0], rest])
        .expect("same size");
    let xid = x.id();
    tape.record(v, vec![x], &[], false, move |dy, ctx| {
        ctx.accumulate(xid, dy.reshape(&s).expect("same size"));
    })
}

/// Sum of all elements, a scalar (accumulated in f64).
pub fn sum(tape: &mut Tape, x: Var) -> Var {
    reduce(tape, x, 1.0)
}

/// Mean of all elements, a scalar.
pub fn mean(tape: &mut Tape, x: Var) -> Var {
    let n = tape.value(&x).len();
    reduce(tape, x, 1.0 / n as f64)
}

fn reduce(tape: &mut Tape, x: Var, scale: f64) -> Var {
    let s = tape.shape(&x).to_vec();
    let v = Tensor::scalar((tape.value(&x).sum() * scale) as f32);
    let xid = x.id();
    tape.record(v, vec![x], &[], false, move |dy, ctx| {
        let g = dy.data()[0] * scale as f32;
        ctx.accumulate(xid, Tensor::full(&s, g));
    })
}
