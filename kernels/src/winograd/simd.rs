//! AVX register transposes for the Winograd data transforms. The transforms' arithmetic is
//! plain lane-wise code that LLVM vectorises well; moving values between "one vector per tile
//! row" and "one vector per tile column" is what it does badly (element inserts, blends and
//! stack round trips), so those moves are written out here. Pure data movement: the bits are
//! those of the scalar code.

use super::transform::V;
use core::arch::x86_64::*;

/// 8 × 8 transpose: `out[j][l] = rows[l][j]`.
///
/// # Safety
/// The CPU must support AVX (every caller runs inside an AVX2 + FMA dispatch).
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn transpose8(rows: &[V; 8]) -> [V; 8] {
    let r: [__m256; 8] = std::array::from_fn(|l| _mm256_loadu_ps(rows[l].as_ptr()));
    let o = crate::micro::avx2::transpose8x8(r);
    let mut out = [[0.0f32; 8]; 8];
    for (d, v) in out.iter_mut().zip(o) {
        _mm256_storeu_ps(d.as_mut_ptr(), v);
    }
    out
}

/// Stores one output row `r` of 8 tiles' 4 × 4 outputs: `cols[c][l]` is column `c` of lane
/// (tile) `l`; lane `l`'s 4 floats go to `dst[l]` (one tile row, contiguous).
///
/// # Safety
/// AVX as above; every `dst[l]` must be valid for writing 4 floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn store_rows4(cols: &[V; 4], dst: &[*mut f32; 8]) {
    let c: [__m256; 4] = std::array::from_fn(|i| _mm256_loadu_ps(cols[i].as_ptr()));
    let t0 = _mm256_unpacklo_ps(c[0], c[1]);
    let t1 = _mm256_unpackhi_ps(c[0], c[1]);
    let t2 = _mm256_unpacklo_ps(c[2], c[3]);
    let t3 = _mm256_unpackhi_ps(c[2], c[3]);
    // u_k holds lane k (low half) and lane k + 4 (high half).
    let u = [
        _mm256_shuffle_ps::<0x44>(t0, t2),
        _mm256_shuffle_ps::<0xEE>(t0, t2),
        _mm256_shuffle_ps::<0x44>(t1, t3),
        _mm256_shuffle_ps::<0xEE>(t1, t3),
    ];
    for k in 0..4 {
        _mm_storeu_ps(dst[k], _mm256_castps256_ps128(u[k]));
        _mm_storeu_ps(dst[k + 4], _mm256_extractf128_ps::<1>(u[k]));
    }
}

/// The inverse of [`store_rows4`]: lane `l`'s 4 floats from `src[l]` (one tile row of
/// channel `l`), returned as 4 column vectors `out[c][l]`.
///
/// # Safety
/// AVX as above; every `src[l]` must be valid for reading 4 floats.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn load_rows4(src: &[*const f32; 8]) -> [V; 4] {
    // y_k: lane k in the low half, lane k + 4 in the high half.
    let y: [__m256; 4] = std::array::from_fn(|k| {
        _mm256_insertf128_ps::<1>(
            _mm256_castps128_ps256(_mm_loadu_ps(src[k])),
            _mm_loadu_ps(src[k + 4]),
        )
    });
    let t0 = _mm256_unpacklo_ps(y[0], y[1]);
    let t1 = _mm256_unpackhi_ps(y[0], y[1]);
    let t2 = _mm256_unpacklo_ps(y[2], y[3]);
    let t3 = _mm256_unpackhi_ps(y[2], y[3]);
    let c = [
        _mm256_shuffle_ps::<0x44>(t0, t2),
        _mm256_shuffle_ps::<0xEE>(t0, t2),
        _mm256_shuffle_ps::<0x44>(t1, t3),
        _mm256_shuffle_ps::<0xEE>(t1, t3),
    ];
    let mut out = [[0.0f32; 8]; 4];
    for (d, v) in out.iter_mut().zip(c) {
        _mm256_storeu_ps(d.as_mut_ptr(), v);
    }
    out
}

/// 8 floats from `ptr`, lanes whose `mask` entry is 0 read as 0 without touching memory.
///
/// # Safety
/// AVX as above; `ptr + l` must be readable for every lane `l` with a nonzero mask entry.
#[inline]
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn load_masked(ptr: *const f32, mask: &[i32; 8]) -> V {
    let m = _mm256_loadu_si256(mask.as_ptr() as *const __m256i);
    let mut out = [0.0f32; 8];
    _mm256_storeu_ps(out.as_mut_ptr(), _mm256_maskload_ps(ptr, m));
    out
}
