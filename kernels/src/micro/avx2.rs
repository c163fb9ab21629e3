//! AVX2 + FMA microkernel: 6 rows of A broadcast against two 8-float vectors of B, the
//! classic 6×16 shape: 12 accumulators, 2 B vectors and a broadcast fill 15 of the 16 ymm
//! registers.

use super::{Isa, Micro};
use core::arch::x86_64::*;

const MR: usize = 6;
const NV: usize = 2;
const NR: usize = NV * 8;

pub(super) static MICRO: Micro = Micro {
    isa: Isa::Avx2,
    mr: MR,
    nr: NR,
    tile,
};

/// # Safety
/// See [`super::TileFn`]; the CPU must support AVX2 and FMA (checked by [`Isa::supported`]
/// before [`Micro::for_isa`] hands this kernel out).
unsafe fn tile(kc: usize, a: *const f32, b: *const f32, c: *mut f32, rsc: usize, accumulate: bool) {
    // SAFETY: forwarded contract; AVX2 and FMA are present (see above).
    unsafe { kernel::<MR, NV>(kc, a, b, c, rsc, accumulate) }
}

/// `C[M × 8 V] (+)= A_panel · B_panel`; with `accumulate` the accumulators start from C.
///
/// # Safety
/// AVX2 and FMA must be available; `a` holds `kc * M` floats, `b` `kc * 8 V`, and `c` is
/// valid for `M` rows of `8 V` floats at row stride `rsc`.
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel<const M: usize, const V: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    let nr = V * 8;
    let mut acc = [[_mm256_setzero_ps(); V]; M];
    // SAFETY (whole body): every pointer offset stays inside the extents the caller
    // guarantees: rows i < M of C at stride rsc, columns < 8 V; steps p < kc of both panels.
    unsafe {
        if accumulate {
            for (i, row) in acc.iter_mut().enumerate() {
                for (v, r) in row.iter_mut().enumerate() {
                    *r = _mm256_loadu_ps(c.add(i * rsc + v * 8));
                }
            }
        }
        let (mut pa, mut pb) = (a, b);
        for _ in 0..kc {
            let mut bv = [_mm256_setzero_ps(); V];
            for (v, r) in bv.iter_mut().enumerate() {
                *r = _mm256_loadu_ps(pb.add(v * 8));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let ai = _mm256_broadcast_ss(&*pa.add(i));
                for (r, bb) in row.iter_mut().zip(&bv) {
                    *r = _mm256_fmadd_ps(ai, *bb, *r);
                }
            }
            pa = pa.add(M);
            pb = pb.add(nr);
        }
        for (i, row) in acc.iter().enumerate() {
            for (v, r) in row.iter().enumerate() {
                _mm256_storeu_ps(c.add(i * rsc + v * 8), *r);
            }
        }
    }
}
