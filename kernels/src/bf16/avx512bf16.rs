//! The AVX512-BF16 microkernel: `MR` rows of A pairs broadcast against two 16-lane vectors
//! of B pairs, `MR × 2` zmm accumulators, one `vdpbf16ps` each per K-pair.

use super::pack::{MR, NR};
use core::arch::x86_64::*;

/// Pair steps ahead the kernels prefetch the operand they stream, as the f32 kernels do (the
/// weights: A in the tiles, B in the by-pixels kernel): on a Zen 5 EPYC a bf16 training step
/// ran 1–7 % faster and inference 6–18 % (`docs/benchmarks.md`). No value changes.
const PREFETCH_STEPS: usize = 64;

pub(super) fn tile(kp: usize, a: &[u32], b: &[u32], tile: &mut [f32; MR * NR]) {
    assert!(
        a.len() == kp * MR && b.len() == kp * NR,
        "bf16 tile: panel sizes"
    );
    assert!(
        is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16"),
        "bf16 tile: no AVX512-BF16"
    );
    // SAFETY: the CPU has AVX-512F and AVX512-BF16 (asserted above); the slices' sizes are
    // the ones `kernel` reads (asserted above).
    unsafe { kernel(a, b, tile) }
}

/// # Safety
/// AVX-512F and AVX512-BF16 must be available; `b.len() == a.len() / MR * NR`.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn kernel(a: &[u32], b: &[u32], tile: &mut [f32; MR * NR]) {
    // SAFETY: forwarded; the tile is MR rows of NR floats at stride NR.
    unsafe {
        kernel_raw::<2>(
            a.len() / MR,
            a.as_ptr(),
            b.as_ptr(),
            tile.as_mut_ptr(),
            NR,
            true,
        )
    }
}

/// The microkernel on raw pointers: `C (+)=` over `kp` pairs, C at row stride `rsc`
/// (without `accumulate` the sums start from +0 and C's old contents are ignored).
///
/// # Safety
/// AVX-512F and AVX512-BF16 must be available; `a` must hold `kp * MR` words, `b`
/// `kp * NR`, and `c` must be valid for `MR` rows of `NR` floats at stride `rsc`.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn kernel_raw<const NV: usize>(
    kp: usize,
    a: *const u32,
    b: *const u32,
    t: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    // SAFETY: B's step p is the packed panel's, inside it (forwarded contract).
    unsafe { steps::<NV>(kp, a, |p| b.add(p * NV * 16), t, rsc, accumulate) }
}

/// The tile over `kp` pair steps, B's step `p` (`NV` vectors) at `b_at(p)`: `MR` rows of A
/// broadcast against it, `MR × NV` accumulators, C at row stride `rsc`, from C's values with
/// `accumulate`, else from +0.
///
/// # Safety
/// AVX-512F and AVX512-BF16; `a` holds `kp * MR` words, `b_at(p)` points at `16 * NV`
/// readable words for every `p < kp`, and `c` is valid for `MR` rows of `16 * NV` floats at
/// stride `rsc`.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn steps<const NV: usize>(
    kp: usize,
    a: *const u32,
    b_at: impl Fn(usize) -> *const u32,
    t: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    let mut acc = [[_mm512_setzero_ps(); NV]; MR];
    if accumulate {
        for (r, v) in acc.iter_mut().enumerate() {
            for (q, vq) in v.iter_mut().enumerate() {
                // SAFETY: row r of C holds NV × 16 floats.
                unsafe { *vq = _mm512_loadu_ps(t.add(r * rsc + 16 * q)) };
            }
        }
    }
    for p in 0..kp {
        // A hint only: never faults, so it may point past the panel.
        _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add((p + PREFETCH_STEPS) * MR).cast());
        // SAFETY: pair step p: NV × 16 words of B at b_at(p) and MR of A.
        unsafe {
            let bp = b_at(p);
            let mut bv = [_mm512_setzero_si512(); NV];
            for (q, x) in bv.iter_mut().enumerate() {
                *x = _mm512_loadu_si512(bp.add(16 * q).cast());
            }
            let ap = a.add(p * MR);
            for (r, v) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_epi32(*ap.add(r) as i32);
                for (vq, &x) in v.iter_mut().zip(&bv) {
                    dp(vq, av, x);
                }
            }
        }
    }
    for (r, v) in acc.iter().enumerate() {
        for (q, vq) in v.iter().enumerate() {
            // SAFETY: as the loads above.
            unsafe { _mm512_storeu_ps(t.add(r * rsc + 16 * q), *vq) };
        }
    }
}

/// [`crate::micro::TileFn`] of the AVX512-BF16 pair kernel (`kc` counts pairs), on 8 × 48
/// tiles: three vectors of B, 24 accumulators (a train step in bf16 direct everywhere took
/// 3.5 % less CPU time than on 8 × 32).
///
/// # Safety
/// As `TileFn`, with 48-column panels and C tiles; the path's support was checked when its
/// `Micro` was handed out.
pub(super) unsafe fn micro_tile(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded contract; pair words are as large and aligned as f32.
    unsafe { kernel_raw::<3>(kc, a.cast(), b.cast(), c, rsc, accumulate) }
}

/// [`super::OffsetsFn`] of the AVX512-BF16 kernel: `nv` (1 to 3) vectors of B per step, read
/// at `b + offs[p]`.
///
/// # Safety
/// As `OffsetsFn`; the path's support was checked when its `Micro` was handed out.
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
    // SAFETY: forwarded contract.
    unsafe {
        match nv {
            1 => kernel_offsets::<1>(kp, a, b, offs, c, rsc, accumulate),
            2 => kernel_offsets::<2>(kp, a, b, offs, c, rsc, accumulate),
            3 => kernel_offsets::<3>(kp, a, b, offs, c, rsc, accumulate),
            _ => panic!("bf16 offsets kernel: 1 to 3 vectors"),
        }
    }
}

/// `C[MR × 16·NV] =` the sum over `kp` pairs of A's step `p` (MR words) against the `NV`
/// vectors of B at `b + offs[p]`, from +0 (or C's values with `accumulate`): the implicit GEMMs
/// of `crate::conv` (B read in place from the input, no packed panel).
///
/// # Safety
/// AVX-512F and AVX512-BF16; `a` holds `kp * MR` words, `offs` `kp` offsets, each with
/// `16 * NV` readable words at `b + offs[p]`; `c` valid for `MR` rows of `16 * NV` floats at
/// stride `rsc`.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn kernel_offsets<const NV: usize>(
    kp: usize,
    a: *const u32,
    b: *const u32,
    offs: *const u32,
    t: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    // SAFETY: step p's offset, with 16·NV readable words at b + offs[p] (the contract).
    unsafe { steps::<NV>(kp, a, |p| b.add(*offs.add(p) as usize), t, rsc, accumulate) }
}

/// [`super::PixelsFn`] of the AVX512-BF16 kernel.
///
/// # Safety
/// As `PixelsFn`; the path's support was checked when its `Micro` was handed out.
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
    // SAFETY: forwarded contract.
    unsafe { kernel_pixels(kp, rows, offs, b, c, rsc, accumulate) }
}

/// `C[PIX_MR × 64] =` the sum over `kp` pairs of the weights' step `p` (64 words, four
/// vectors) against each row's input word at `rows[r] + offs[p]` (broadcast), from +0; the
/// weights are the instruction's first source, as in every pair kernel.
///
/// # Safety
/// AVX-512F and AVX512-BF16; as [`super::PixelsFn`].
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn kernel_pixels(
    kp: usize,
    rows: *const *const u32,
    offs: *const u32,
    b: *const u32,
    t: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
    const R: usize = super::pack::PIX_MR;
    // SAFETY: `rows` holds PIX_MR pointers (the contract).
    let rp: [*const u32; R] = unsafe { std::array::from_fn(|r| *rows.add(r)) };
    let mut acc = [[_mm512_setzero_ps(); 4]; R];
    if accumulate {
        for (r, v) in acc.iter_mut().enumerate() {
            for (q, vq) in v.iter_mut().enumerate() {
                // SAFETY: row r of C holds 64 floats.
                unsafe { *vq = _mm512_loadu_ps(t.add(r * rsc + 16 * q)) };
            }
        }
    }
    for p in 0..kp {
        // The weights' step p + PREFETCH_STEPS / 4 (4 KiB ahead), all four lines; hints only.
        let ahead = b.wrapping_add((p + PREFETCH_STEPS / 4) * 64).cast::<i8>();
        for line in 0..4 {
            _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64 * line));
        }
        // SAFETY: step p's offset, its 64 weight words, and one word per row at the offset.
        unsafe {
            let o = *offs.add(p) as usize;
            let bp = b.add(p * 64);
            let mut bv = [_mm512_setzero_si512(); 4];
            for (q, x) in bv.iter_mut().enumerate() {
                *x = _mm512_loadu_si512(bp.add(16 * q).cast());
            }
            for (r, v) in acc.iter_mut().enumerate() {
                let av = _mm512_set1_epi32(*rp[r].add(o) as i32);
                for (vq, &x) in v.iter_mut().zip(&bv) {
                    dp(vq, x, av);
                }
            }
        }
    }
    for (r, v) in acc.iter().enumerate() {
        for (q, vq) in v.iter().enumerate() {
            // SAFETY: row r of C holds 64 floats.
            unsafe { _mm512_storeu_ps(t.add(r * rsc + 16 * q), *vq) };
        }
    }
}

/// `acc = vdpbf16ps(acc, a, b)` with A as the first source: when both sources hold a NaN
/// the instruction returns the first one's (see [`super::emu::dp_step`]), and the intrinsic's
/// operands may be commuted by the compiler (to fold a broadcast load), so the order is
/// pinned here in assembly.
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
fn dp(acc: &mut __m512, a: __m512i, b: __m512i) {
    // SAFETY: a register-only instruction of a feature this function requires; it reads
    // and writes only the three registers named.
    unsafe {
        core::arch::asm!(
            "vdpbf16ps {acc}, {a}, {b}",
            acc = inout(zmm_reg) *acc,
            a = in(zmm_reg) a,
            b = in(zmm_reg) b,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
}
