//! Elementwise activations. Both save their output (not input): ReLU's mask and tanh's
//! derivative 1 − y² are functions of y, so the input can be overwritten in place.

use super::common::PAR_MIN;
use crate::autodiff::{Tape, Var};
use rayon::prelude::*;

fn map_inplace(t: &mut [f32], f: impl Fn(f32) -> f32 + Sync) {
    if t.len() >= PAR_MIN {
        t.par_chunks_mut(PAR_MIN)
            .for_each(|c| c.iter_mut().for_each(|v| *v = f(*v)));
    } else {
        t.iter_mut().for_each(|v| *v = f(*v));
    }
}

fn zip_inplace(dy: &mut [f32], y: &[f32], f: impl Fn(f32, f32) -> f32 + Sync) {
    if dy.len() >= PAR_MIN {
        dy.par_chunks_mut(PAR_MIN)
            .zip(y.par_chunks(PAR_MIN))
            .for_each(|(d, y)| d.iter_mut().zip(y).for_each(|(d, &y)| *d = f(*d, y)));
    } else {
        dy.iter_mut().zip(y).for_each(|(d, &y)| *d = f(*d, y));
    }
}

/// max(x, 0). The gradient at exactly 0 is 0, as in PyTorch.
pub fn relu(tape: &mut Tape, x: Var) -> Var {
    let mut v = tape.take_or_clone(&x);
    map_inplace(v.data_mut(), |a| if a > 0.0 { a } else { 0.0 });
    let xid = x.id();
    tape.record(v, vec![x], &[Tape::OUTPUT], false, move |mut dy, ctx| {
        zip_inplace(dy.data_mut(), ctx.output().data(), |d, y| {
            if y > 0.0 {
                d
            } else {
                0.0
            }
        });
        ctx.accumulate(xid, dy);
    })
}

/// tanh(x).
pub fn tanh(tape: &mut Tape, x: Var) -> Var {
    let mut v = tape.take_or_clone(&x);
    map_inplace(v.data_mut(), f32::tanh);
    let xid = x.id();
    tape.record(v, vec![x], &[Tape::OUTPUT], false, move |mut dy, ctx| {
        zip_inplace(dy.data_mut(), ctx.output().data(), |d, y| d * (1.0 - y * y));
        ctx.accumulate(xid, dy);
    })
}
