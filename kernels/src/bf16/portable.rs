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

/// [`crate::micro::TileFn`] of the portable pair kernel (`kc` counts pairs) on 8 × 48 tiles,
/// the AVX512-BF16 kernel's: the same sums in the same order as [`tile`].
///
/// # Safety
/// As `TileFn`: `a` holds `kc * MR` words, `b` `kc * 48`; `c` is valid for `MR` rows of 48
/// floats at stride `rsc`.
pub(super) unsafe fn micro_tile(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded contract.
    unsafe { tile_n::<48>(kc, a, b, c, rsc, accumulate) }
}

/// The pair kernel on `MR × N` tiles: [`dp_pair`] per element over the pairs in order.
///
/// # Safety
/// `a` holds `kc * MR` words, `b` `kc * N`; `c` is valid for `MR` rows of `N` floats at stride
/// `rsc`.
unsafe fn tile_n<const N: usize>(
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
            std::slice::from_raw_parts(b as *const u32, kc * N),
        )
    };
    for r in 0..MR {
        // SAFETY: row r of C holds N floats; nothing else touches C during the call.
        let row = unsafe { std::slice::from_raw_parts_mut(c.add(r * rsc), N) };
        if !accumulate {
            row.fill(0.0);
        }
        for (ap, bp) in a.chunks_exact(MR).zip(b.chunks_exact(N)) {
            for (t, &bw) in row.iter_mut().zip(bp) {
                *t = dp_pair(*t, ap[r], bw);
            }
        }
    }
}

/// [`super::OffsetsFn`] of the portable kernel: the AVX512-BF16 kernel's sums, element by
/// element in the same order.
///
/// # Safety
/// As `OffsetsFn`.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn micro_offsets(
    nv: usize,
    kp: usize,
    a: *const u32,
    b: *const u32,
    offs: *const u32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    assert!((1..=3).contains(&nv), "bf16 offsets kernel: 1 to 3 vectors");
    let n = 16 * nv;
    // SAFETY: forwarded contract: `a` holds kp × MR words, `offs` kp offsets.
    let (a, offs) = unsafe {
        (
            std::slice::from_raw_parts(a, kp * MR),
            std::slice::from_raw_parts(offs, kp),
        )
    };
    for r in 0..MR {
        // SAFETY: row r of C holds n floats; nothing else touches C during the call.
        let row = unsafe { std::slice::from_raw_parts_mut(c.add(r * rsc), n) };
        if !accumulate {
            row.fill(0.0);
        }
        for (ap, &o) in a.chunks_exact(MR).zip(offs) {
            // SAFETY: n words are readable at b + o (the contract).
            let bp = unsafe { std::slice::from_raw_parts(b.add(o as usize), n) };
            for (t, &bw) in row.iter_mut().zip(bp) {
                *t = dp_pair(*t, ap[r], bw);
            }
        }
    }
}

/// [`super::PixelsFn`] of the portable kernel: the AVX512-BF16 kernel's sums, element by
/// element in the same order, the weight word first.
///
/// # Safety
/// As `PixelsFn`.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn micro_pixels(
    kp: usize,
    rows: *const *const u32,
    offs: *const u32,
    b: *const u32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    const R: usize = super::pack::PIX_MR;
    // SAFETY: forwarded contract: PIX_MR row pointers, kp offsets, kp × 64 weight words.
    let (rows, offs, b) = unsafe {
        (
            std::slice::from_raw_parts(rows, R),
            std::slice::from_raw_parts(offs, kp),
            std::slice::from_raw_parts(b, kp * 64),
        )
    };
    for (r, &rp) in rows.iter().enumerate() {
        // SAFETY: row r of C holds 64 floats; nothing else touches C during the call.
        let row = unsafe { std::slice::from_raw_parts_mut(c.add(r * rsc), 64) };
        if !accumulate {
            row.fill(0.0);
        }
        for (bp, &o) in b.chunks_exact(64).zip(offs) {
            // SAFETY: one word is readable at rows[r] + offs[p] (the contract).
            let x = unsafe { *rp.add(o as usize) };
            for (t, &w) in row.iter_mut().zip(bp) {
                *t = dp_pair(*t, w, x);
            }
        }
    }
}
