//! NEON microkernel (aarch64 only): 8 rows of A broadcast against two 4-float vectors of B,
//! 16 accumulators of the 32 q registers. Written plainly; not measured (no aarch64 machine).

use super::isa::Isa;
use super::kernel::Micro;
use core::arch::aarch64::*;

const MR: usize = 8;
const NV: usize = 2;
const NR: usize = NV * 4;

pub(super) static MICRO: Micro = Micro::plain(Isa::Neon, MR, NR, tile);

/// # Safety
/// See [`super::kernel::TileFn`]: `a` holds `kc * MR`, `b` `kc * NR` floats; `c` is an `MR × NR` tile
/// at row stride `rsc`. NEON is part of every aarch64 target this crate builds for.
unsafe fn tile(kc: usize, a: *const f32, b: *const f32, c: *mut f32, rsc: usize, accumulate: bool) {
    // SAFETY: forwarded contract; NEON is present (checked by `Isa::supported`).
    unsafe { kernel(kc, a, b, c, rsc, accumulate) }
}

/// # Safety
/// As [`tile`].
#[target_feature(enable = "neon")]
unsafe fn kernel(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    let mut acc = [[vdupq_n_f32(0.0); NV]; MR];
    // SAFETY (whole body): offsets stay inside the caller's extents: rows i < MR of C at
    // stride rsc, columns < NR; steps p < kc of both panels.
    unsafe {
        if accumulate {
            for (i, row) in acc.iter_mut().enumerate() {
                for (v, r) in row.iter_mut().enumerate() {
                    *r = vld1q_f32(c.add(i * rsc + v * 4));
                }
            }
        }
        let (mut pa, mut pb) = (a, b);
        for _ in 0..kc {
            let b0 = vld1q_f32(pb);
            let b1 = vld1q_f32(pb.add(4));
            for (i, row) in acc.iter_mut().enumerate() {
                let ai = *pa.add(i);
                row[0] = vfmaq_n_f32(row[0], b0, ai);
                row[1] = vfmaq_n_f32(row[1], b1, ai);
            }
            pa = pa.add(MR);
            pb = pb.add(NR);
        }
        for (i, row) in acc.iter().enumerate() {
            for (v, r) in row.iter().enumerate() {
                vst1q_f32(c.add(i * rsc + v * 4), *r);
            }
        }
    }
}
