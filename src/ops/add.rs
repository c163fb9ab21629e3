//! Elementwise sum of two same-shaped values (the residual connection).

use super::common::PAR_MIN;
use crate::autodiff::{Tape, Var};
use rayon::prelude::*;

/// a + b. Works in place in `a`'s buffer when `a` is not needed elsewhere.
pub fn add(tape: &mut Tape, a: Var, b: Var) -> Var {
    assert_eq!(
        tape.shape(&a),
        tape.shape(&b),
        "add: operands must have the same shape"
    );
    let mut v = tape.take_or_clone(&a);
    {
        let bv = tape.value(&b).data();
        let av = v.data_mut();
        if av.len() >= PAR_MIN {
            av.par_chunks_mut(PAR_MIN)
                .zip(bv.par_chunks(PAR_MIN))
                .for_each(|(x, y)| x.iter_mut().zip(y).for_each(|(x, y)| *x += y));
        } else {
            av.iter_mut().zip(bv).for_each(|(x, y)| *x += y);
        }
    }
    let (ia, ib) = (a.id(), b.id());
    tape.record(v, vec![a, b], &[], false, move |dy, ctx| {
        match (ctx.needs_grad(ia), ctx.needs_grad(ib)) {
            (true, true) => {
                ctx.accumulate(ib, dy.clone());
                ctx.accumulate(ia, dy);
            }
            (true, false) => ctx.accumulate(ia, dy),
            (false, true) => ctx.accumulate(ib, dy),
            (false, false) => {}
        }
    })
}
