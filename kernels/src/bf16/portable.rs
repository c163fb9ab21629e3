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

/// [`crate::micro::TileFn`] of the portable pair kernel (`kc` counts pairs): the same sums in
/// the same order as [`tile`].
///
/// # Safety
/// As `TileFn`: `a` holds `kc * MR` words, `b` `kc * NR`; `c` is valid for `MR` rows of `NR`
/// floats at stride `rsc`.
pub(super) unsafe fn micro_tile(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded contract; pair words are as large and aligned as f32.
    let (a, b) = unsafe {
        (
            std::slice::from_raw_parts(a as *const u32, kc * MR),
            std::slice::from_raw_parts(b as *const u32, kc * NR),
        )
    };
    let mut t = [0f32; MR * NR];
    for r in 0..MR {
        if accumulate {
            // SAFETY: row r of C holds NR floats.
            let src = unsafe { std::slice::from_raw_parts(c.add(r * rsc), NR) };
            t[r * NR..][..NR].copy_from_slice(src);
        }
    }
    tile(kc, a, b, &mut t);
    for r in 0..MR {
        // SAFETY: as above; nothing else touches C during the call.
        let dst = unsafe { std::slice::from_raw_parts_mut(c.add(r * rsc), NR) };
        dst.copy_from_slice(&t[r * NR..][..NR]);
    }
}
