//! AVX-512F microkernel: `MR` rows of A broadcast against `NV` 16-float vectors of B, so a
//! tile keeps `MR * NV` accumulators in zmm registers (of 32). 8×48 was the fastest shape
//! measured on an Ice Lake Xeon (one thread, panels in cache, kc 96–192): ≈ 187–190 GFLOP/s,
//! against 14×32 ≈ 168–176, 12×32 ≈ 167–171, 6×64 ≈ 180–186 (falling to ≈ 127 at kc 192),
//! 8×32 ≈ 145–152; and 8 divides every ResNet channel count, the M of the conv GEMMs. Its
//! `kc × 48` B micro-panel must stay in L1, hence `Micro::kc` = 192.

use super::isa::Isa;
use super::kernel::Micro;
use core::arch::x86_64::*;

const MR: usize = 8;
const NV: usize = 3;
const NR: usize = NV * 16;

/// How many K steps ahead the kernel prefetches its A panel (2 KiB at 8 rows). The drivers
/// stream A (packed or transformed weights, up to 9.4 MB on layer 4) from beyond L2, and the
/// hardware prefetchers did not keep up: on a Zen 5 EPYC a training step ran 2–9 % faster
/// and inference 11–19 % (`docs/benchmarks.md`). No value changes.
const PREFETCH_STEPS: usize = 64;

pub(super) static MICRO: Micro = Micro {
    isa: Isa::Avx512,
    mr: MR,
    nr: NR,
    tile,
    partial: Some(partial),
    // AVX-512F implies AVX2 on every CPU that has it; the 8×8 ymm transpose is enough here.
    pack_t: super::avx2::pack_t,
    pairs: false,
};

/// 8×32 tiles: for GEMMs whose N is a multiple of 32 but not of 48 (64 input channels in
/// Winograd backward-weight, where 8×48 tiles would multiply a third padding).
pub(super) static MICRO_8X32: Micro = Micro {
    isa: Isa::Avx512,
    mr: 8,
    nr: 32,
    tile: tile_8x32,
    partial: Some(partial_8x32),
    pack_t: super::avx2::pack_t,
    pairs: false,
};

/// # Safety
/// As [`tile`].
unsafe fn tile_8x32(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded contract; AVX-512F is present (see `tile`).
    unsafe { kernel::<8, 2>(kc, a, b, c, rsc, accumulate) }
}

/// # Safety
/// See [`super::kernel::PartialFn`]; AVX-512F is present (see `tile`).
#[allow(clippy::too_many_arguments)]
unsafe fn partial(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
    m_eff: usize,
    n_eff: usize,
) {
    // SAFETY: forwarded contract.
    unsafe { kernel_masked::<MR, NV>(kc, a, b, c, rsc, accumulate, m_eff, n_eff) }
}

/// # Safety
/// As [`partial`].
#[allow(clippy::too_many_arguments)]
unsafe fn partial_8x32(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
    m_eff: usize,
    n_eff: usize,
) {
    // SAFETY: forwarded contract.
    unsafe { kernel_masked::<8, 2>(kc, a, b, c, rsc, accumulate, m_eff, n_eff) }
}

/// # Safety
/// See [`super::kernel::TileFn`]; the CPU must support AVX-512F (checked by [`Isa::supported`]
/// before [`Micro::for_isa`] hands this kernel out).
unsafe fn tile(kc: usize, a: *const f32, b: *const f32, c: *mut f32, rsc: usize, accumulate: bool) {
    // SAFETY: forwarded contract; AVX-512F is present (see above).
    unsafe { kernel::<MR, NV>(kc, a, b, c, rsc, accumulate) }
}

/// `C[MR × 16 NV] (+)= A_panel · B_panel`. With `accumulate` the accumulators start from C,
/// so splitting K into blocks gives the same bits as one pass.
///
/// # Safety
/// AVX-512F must be available; `a` holds `kc * MR` floats, `b` `kc * 16 NV`, and `c` is
/// valid for `MR` rows of `16 NV` floats at row stride `rsc`.
#[target_feature(enable = "avx512f")]
unsafe fn kernel<const M: usize, const V: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded contract (a full tile: every row and column).
    unsafe { kernel_body::<M, V, false>(kc, a, b, c, rsc, accumulate, M, V * 16) }
}

/// [`kernel`] on an edge tile: C's rows `0..m_eff`, columns `0..n_eff` loaded and stored under
/// masks (other rows and lanes are computed from the panels' zero padding and dropped). The
/// same FMAs in the same order as [`kernel`], so the same bits.
///
/// # Safety
/// AVX-512F must be available; `a` holds `kc * M` floats, `b` `kc * 16 V`, and `c` is valid
/// for `m_eff <= M` rows of `n_eff <= 16 V` floats at row stride `rsc`.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_masked<const M: usize, const V: usize>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
    m_eff: usize,
    n_eff: usize,
) {
    // SAFETY: forwarded contract.
    unsafe { kernel_body::<M, V, true>(kc, a, b, c, rsc, accumulate, m_eff, n_eff) }
}

/// The one body of [`kernel`] and [`kernel_masked`]: with `MASKED`, C is touched only in rows
/// `0..m_eff` and, under masks, columns `0..n_eff`; without, in the whole tile.
///
/// # Safety
/// As [`kernel_masked`] (with `m_eff = M`, `n_eff = 16 V` when not `MASKED`).
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_body<const M: usize, const V: usize, const MASKED: bool>(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
    m_eff: usize,
    n_eff: usize,
) {
    let nr = V * 16;
    let rows = if MASKED { m_eff } else { M };
    let masks: [__mmask16; V] = core::array::from_fn(|v| {
        let cols = n_eff.saturating_sub(v * 16).min(16);
        ((1u32 << cols) - 1) as __mmask16
    });
    let mut acc = [[_mm512_setzero_ps(); V]; M];
    // SAFETY (whole body): C is only touched in rows i < rows and (masked) columns < n_eff,
    // inside the extents the caller guarantees; steps p < kc of both panels are read.
    unsafe {
        if accumulate {
            for (i, row) in acc.iter_mut().enumerate().take(rows) {
                for (v, r) in row.iter_mut().enumerate() {
                    let p = c.add(i * rsc + v * 16);
                    *r = if MASKED {
                        _mm512_maskz_loadu_ps(masks[v], p)
                    } else {
                        _mm512_loadu_ps(p)
                    };
                }
            }
        }
        let (mut pa, mut pb) = (a, b);
        for _ in 0..kc {
            // A hint only: never faults, so it may point past the panel.
            _mm_prefetch::<_MM_HINT_T0>(pa.wrapping_add(M * PREFETCH_STEPS).cast());
            let mut bv = [_mm512_setzero_ps(); V];
            for (v, r) in bv.iter_mut().enumerate() {
                *r = _mm512_loadu_ps(pb.add(v * 16));
            }
            for (i, row) in acc.iter_mut().enumerate() {
                let ai = _mm512_set1_ps(*pa.add(i));
                for (r, bb) in row.iter_mut().zip(&bv) {
                    *r = _mm512_fmadd_ps(ai, *bb, *r);
                }
            }
            pa = pa.add(M);
            pb = pb.add(nr);
        }
        for (i, row) in acc.iter().enumerate().take(rows) {
            for (v, r) in row.iter().enumerate() {
                let p = c.add(i * rsc + v * 16);
                if MASKED {
                    _mm512_mask_storeu_ps(p, masks[v], *r);
                } else {
                    _mm512_storeu_ps(p, *r);
                }
            }
        }
    }
}
