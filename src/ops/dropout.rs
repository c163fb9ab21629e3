//! Inverted dropout: in training, zero each element with probability `p` and scale the rest by
//! 1/(1−p); in evaluation, the identity. The mask comes from a counter-based hash of
//! (seed, index), so it is the same whatever the thread count.

use super::common::Mode;
use crate::autodiff::{Tape, Var};

/// SplitMix64 finaliser: a good 64-bit mix of the counter.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^ (z >> 31)
}

/// Keep-mask for `n` elements: true with probability 1 − p.
pub fn dropout_mask(n: usize, p: f32, seed: u64) -> Vec<bool> {
    let base = mix(seed ^ 0x9e3779b97f4a7c15);
    (0..n)
        .map(|i| {
            let u = (mix(base.wrapping_add(i as u64)) >> 40) as f32 / (1u64 << 24) as f32;
            u >= p
        })
        .collect()
}

pub fn dropout(tape: &mut Tape, x: Var, p: f32, mode: Mode, seed: u64) -> Var {
    assert!(
        (0.0..1.0).contains(&p),
        "dropout: p must be in [0, 1), got {p}"
    );
    if mode == Mode::Eval || p == 0.0 {
        return x;
    }
    let scale = 1.0 / (1.0 - p);
    let mut v = tape.take_or_clone(&x);
    let mask = dropout_mask(v.len(), p, seed);
    for (a, &m) in v.data_mut().iter_mut().zip(&mask) {
        *a = if m { *a * scale } else { 0.0 };
    }
    let xid = x.id();
    tape.record(v, vec![x], &[], false, move |mut dy, ctx| {
        for (d, &m) in dy.data_mut().iter_mut().zip(&mask) {
            *d = if m { *d * scale } else { 0.0 };
        }
        ctx.accumulate(xid, dy);
    })
}
