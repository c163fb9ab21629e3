//! AVX2 + FMA microkernel: 6 rows of A broadcast against two 8-float vectors of B, the
//! classic 6×16 shape: 12 accumulators, 2 B vectors and a broadcast fill 15 of the 16 ymm
//! registers.

use super::isa::Isa;
use super::kernel::Micro;
use core::arch::x86_64::*;

const MR: usize = 6;
const NV: usize = 2;
const NR: usize = NV * 8;

/// K steps ahead the kernel prefetches its A panel (3 KiB at 6 rows), as the AVX-512 kernel
/// does: on a Zen 5 EPYC running this path, a training step 12–15 % faster, inference 16–29 %.
const PREFETCH_STEPS: usize = 128;

pub(super) static MICRO: Micro = Micro {
    isa: Isa::Avx2,
    mr: MR,
    nr: NR,
    tile,
    partial: Some(partial),
    pack_t,
    pairs: false,
};

/// # Safety
/// See [`super::kernel::TileFn`]; the CPU must support AVX2 and FMA (checked by [`Isa::supported`]
/// before [`Micro::for_isa`] hands this kernel out).
unsafe fn tile(kc: usize, a: *const f32, b: *const f32, c: *mut f32, rsc: usize, accumulate: bool) {
    // SAFETY: forwarded contract; AVX2 and FMA are present (see above).
    unsafe { kernel::<MR, NV>(kc, a, b, c, rsc, accumulate) }
}

/// # Safety
/// See [`super::kernel::PartialFn`]; AVX2 and FMA are present (see `tile`).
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

/// [`kernel`] on an edge tile: C's rows `0..m_eff`, columns `0..n_eff` loaded and stored
/// under masks (AVX `vmaskmov`: masked-off lanes are never accessed); the same FMAs in the
/// same order, so the same bits.
///
/// # Safety
/// AVX2 and FMA must be available; `a` holds `kc * M` floats, `b` `kc * 8 V`, and `c` is
/// valid for `m_eff <= M` rows of `n_eff <= 8 V` floats at row stride `rsc`.
#[target_feature(enable = "avx2,fma")]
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
    // SAFETY: forwarded contract (a full tile: every row and column).
    unsafe { kernel_body::<M, V, false>(kc, a, b, c, rsc, accumulate, M, V * 8) }
}

/// The one body of [`kernel`] and [`kernel_masked`]: with `MASKED`, C is touched only in rows
/// `0..m_eff` and, under masks, columns `0..n_eff`; without, in the whole tile.
///
/// # Safety
/// As [`kernel_masked`] (with `m_eff = M`, `n_eff = 8 V` when not `MASKED`).
#[target_feature(enable = "avx2,fma")]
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
    let nr = V * 8;
    let rows = if MASKED { m_eff } else { M };
    let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    // Lane l of vector v is active when v·8 + l < n_eff (sign bit set).
    let masks: [__m256i; V] = core::array::from_fn(|v| {
        let cols = n_eff.saturating_sub(v * 8).min(8) as i32;
        _mm256_cmpgt_epi32(_mm256_set1_epi32(cols), lane)
    });
    let mut acc = [[_mm256_setzero_ps(); V]; M];
    // SAFETY (whole body): C is only touched in rows i < rows and (masked) columns < n_eff,
    // inside the extents the caller guarantees; steps p < kc of both panels are read.
    unsafe {
        if accumulate {
            for (i, row) in acc.iter_mut().enumerate().take(rows) {
                for (v, r) in row.iter_mut().enumerate() {
                    let p = c.add(i * rsc + v * 8);
                    *r = if MASKED {
                        _mm256_maskload_ps(p, masks[v])
                    } else {
                        _mm256_loadu_ps(p)
                    };
                }
            }
        }
        let (mut pa, mut pb) = (a, b);
        for _ in 0..kc {
            // A hint only: never faults, so it may point past the panel.
            _mm_prefetch::<_MM_HINT_T0>(pa.wrapping_add(M * PREFETCH_STEPS).cast());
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
        for (i, row) in acc.iter().enumerate().take(rows) {
            for (v, r) in row.iter().enumerate() {
                let p = c.add(i * rsc + v * 8);
                if MASKED {
                    _mm256_maskstore_ps(p, masks[v], *r);
                } else {
                    _mm256_storeu_ps(p, *r);
                }
            }
        }
    }
}

/// [`super::kernel::PackTFn`] in 8×8 blocks transposed in registers, scalar at the edges.
///
/// # Safety
/// As [`Micro::pack_t`]; the CPU must support AVX (implied by the AVX2 and AVX-512 paths
/// that use it, checked by [`Isa::supported`]).
pub(super) unsafe fn pack_t(
    src: *const f32,
    ss: usize,
    rows: usize,
    cols: usize,
    dst: *mut f32,
    w: usize,
) {
    // SAFETY: forwarded contract; AVX is present (see above).
    unsafe { pack_t_avx(src, ss, rows, cols, dst, w) }
}

/// 4 × 4 transposes within each 128-bit half: output `k` holds element `k` of the four inputs'
/// low halves in its low half and of their high halves in its high half. Interleave pairs of
/// rows, then pairs of pairs.
#[inline]
#[target_feature(enable = "avx")]
pub(crate) fn transpose4_halves(c: [__m256; 4]) -> [__m256; 4] {
    let t0 = _mm256_unpacklo_ps(c[0], c[1]);
    let t1 = _mm256_unpackhi_ps(c[0], c[1]);
    let t2 = _mm256_unpacklo_ps(c[2], c[3]);
    let t3 = _mm256_unpackhi_ps(c[2], c[3]);
    [
        _mm256_shuffle_ps::<0x44>(t0, t2),
        _mm256_shuffle_ps::<0xEE>(t0, t2),
        _mm256_shuffle_ps::<0x44>(t1, t3),
        _mm256_shuffle_ps::<0xEE>(t1, t3),
    ]
}

/// 8 × 8 transpose in registers: output `j` holds element `j` of every input row.
/// 4 × 4 transposes of each half of the rows, then swap 128-bit halves.
#[inline]
#[target_feature(enable = "avx")]
pub(crate) fn transpose8x8(r: [__m256; 8]) -> [__m256; 8] {
    let [u0, u1, u2, u3] = transpose4_halves([r[0], r[1], r[2], r[3]]);
    let [u4, u5, u6, u7] = transpose4_halves([r[4], r[5], r[6], r[7]]);
    [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ]
}

#[target_feature(enable = "avx")]
unsafe fn pack_t_avx(
    src: *const f32,
    ss: usize,
    rows: usize,
    cols: usize,
    dst: *mut f32,
    w: usize,
) {
    let (r8, c8) = (rows / 8 * 8, cols / 8 * 8);
    // SAFETY (whole body): reads at l * ss + p with l < rows, p < cols and writes at
    // p * w + l with p < cols, l < w, all inside the caller's extents.
    unsafe {
        for l0 in (0..r8).step_by(8) {
            for p0 in (0..c8).step_by(8) {
                let s = src.add(l0 * ss + p0);
                let r: [__m256; 8] = [
                    _mm256_loadu_ps(s),
                    _mm256_loadu_ps(s.add(ss)),
                    _mm256_loadu_ps(s.add(2 * ss)),
                    _mm256_loadu_ps(s.add(3 * ss)),
                    _mm256_loadu_ps(s.add(4 * ss)),
                    _mm256_loadu_ps(s.add(5 * ss)),
                    _mm256_loadu_ps(s.add(6 * ss)),
                    _mm256_loadu_ps(s.add(7 * ss)),
                ];
                let o = transpose8x8(r);
                let d = dst.add(p0 * w + l0);
                for (q, v) in o.into_iter().enumerate() {
                    _mm256_storeu_ps(d.add(q * w), v);
                }
            }
            // Columns past the last full block of this band of 8 rows.
            for p in c8..cols {
                for l in l0..l0 + 8 {
                    *dst.add(p * w + l) = *src.add(l * ss + p);
                }
            }
        }
        // Rows past the last full band, and the zero lanes (none for a full panel: no call
        // into memset per column then).
        if r8 < rows || rows < w {
            for p in 0..cols {
                let d = dst.add(p * w);
                for l in r8..rows {
                    *d.add(l) = *src.add(l * ss + p);
                }
                for l in rows..w {
                    *d.add(l) = 0.0;
                }
            }
        }
    }
}
