//! The portable bf16 microkernel: [`super::emu::dp_pair`] per element, in the packed layout the
//! AVX512-BF16 kernel reads, so both walk the same pairs in the same order.

use super::emu::dp_pair;
use super::pack::{MR, NR};

pub(super) fn tile(kp: usize, a: &[u32], b: &[u32], tile: &mut [f32; MR * NR]) {
    debug_assert!(a.len() == kp * MR && b.len() == kp * NR);
    for (ap, bp) in a.chunks_exact(MR).zip(b.chunks_exact(NR)) {
        for (row, &aw) in tile.chunks_exact_mut(NR).zip(ap) {
            for (t, &bw) in row.iter_mut().zip(bp) {
                *t = dp_pair(*t, aw, bw);
            }
        }
    }
}
