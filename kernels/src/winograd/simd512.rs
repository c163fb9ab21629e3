//! The data transforms of the forward and backward-data on 16 tiles at once, for the AVX-512
//! path: the 8-lane transform of [`super::simd`] runs its arithmetic, its 8 × 8 window
//! transposes and its stores on half a zmm register. Here each window row of 16 tiles is 16
//! masked loads, paired into 8 zmm registers (tile `k` in the low half, tile `k + 8` in the
//! high half) and transposed within each half, so every add, shuffle and store covers 16
//! tiles. The output transform of 4-wide tiles likewise reads 16 tiles' GEMM outputs per
//! vector and stores each tile row after a 4 × 4 transpose within each 128-bit lane.
//! Backward-weight's input transform runs the same input group with its lanes on 16 input
//! channels of one tile instead of 16 tiles of one channel. The same
//! 1-D transform code as every other path, on [`Z`] (no FMA): the same bits.

use super::transform::{Kind, Lin, Shape, AMAX};
use core::arch::x86_64::*;

/// Tiles per group.
pub(super) const LANES16: usize = 16;

/// One lane vector of 16 tiles (or channels) in a zmm register. Only built from AVX-512 loads
/// (or [`Lin::ZERO`]) inside the AVX-512 transform functions of [`super::forward`] and
/// `backward_weight`, which run only where `wide_input` found AVX-512F, so its operations
/// always run on a CPU with AVX-512F.
#[derive(Clone, Copy)]
#[repr(transparent)]
pub(super) struct Z(__m512);

impl Lin for Z {
    // SAFETY: `__m512` is 16 f32s; all-zero bits are 0.0 in every lane.
    const ZERO: Z = Z(unsafe { std::mem::transmute::<[f32; 16], __m512>([0.0; 16]) });
    #[inline(always)]
    fn add(self, o: Z) -> Z {
        // SAFETY: AVX-512F is present wherever a `Z` exists (see the type).
        Z(unsafe { _mm512_add_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn sub(self, o: Z) -> Z {
        // SAFETY: as above.
        Z(unsafe { _mm512_sub_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn scale(self, k: f32) -> Z {
        // SAFETY: as above.
        Z(unsafe { _mm512_mul_ps(_mm512_set1_ps(k), self.0) })
    }
    #[inline(always)]
    fn neg(self) -> Z {
        // SAFETY: as above. Flipping the sign bit is what scalar negation does.
        Z(unsafe {
            _mm512_castsi512_ps(_mm512_xor_si512(
                _mm512_castps_si512(self.0),
                _mm512_set1_epi32(i32::MIN),
            ))
        })
    }
}

/// Where the 16 tiles of one group read their input windows: for window row `i` and lane `l`,
/// the offset of the row's first column from the channel plane's first element (which may lie
/// in the padding), and the bit mask of the columns to load (bit `j`: column `j`). Rows outside
/// the image, columns outside it or past α, and lanes past the last tile have their bits clear:
/// they read as zero without touching memory.
pub(super) struct InGroup16 {
    pub off: [[isize; LANES16]; AMAX],
    pub mask: [[u8; LANES16]; AMAX],
}

/// Input transform `B_rᵀ d B_c` of one channel of a group of 16 tiles, read from the channel
/// plane at `base` as `g` describes, written as 16-float vectors (one per ξ, lane = tile) to
/// `dst + ξ · xi_stride`.
///
/// # Safety
/// AVX-512F, VL and DQ; every element whose mask bit is set readable at `base`; `dst + ξ ·
/// xi_stride` writable for 16 floats for every ξ < T.
#[inline(always)]
pub(super) unsafe fn input_group16<K: Shape>(
    base: *const f32,
    g: &InGroup16,
    dst: *mut f32,
    xi_stride: usize,
) {
    let aw = K::AW;
    let t = [
        input_row16::<K>(base, g, 0),
        input_row16::<K>(base, g, 1),
        input_row16::<K>(base, g, 2),
        input_row16::<K>(base, g, 3),
        input_row16::<K>(base, g, 4),
        input_row16::<K>(base, g, 5),
    ];
    #[allow(clippy::needless_range_loop)] // j indexes the inner arrays of t
    for j in 0..aw {
        let col = [t[0][j], t[1][j], t[2][j], t[3][j], t[4][j], t[5][j]];
        let o = <K::R as Kind>::bt::<Z>(col);
        for (k, ok) in o.iter().enumerate().take(K::AH) {
            _mm512_storeu_ps(dst.add((k * aw + j) * xi_stride), ok.0);
        }
    }
}

/// Window row `i` of the group's tiles through the row pass `B_cᵀ` (zero past αh).
///
/// # Safety
/// As [`input_group16`].
#[inline(always)]
unsafe fn input_row16<K: Shape>(base: *const f32, g: &InGroup16, i: usize) -> [Z; AMAX] {
    if i >= K::AH {
        return [Z::ZERO; AMAX];
    }
    // Row of tile k in the low half, of tile k + 8 in the high half. A plain loop: through
    // `array::from_fn`'s closure the intrinsics were not inlined into backward-weight's caller.
    let mut z = [_mm512_setzero_ps(); 8];
    for (k, zk) in z.iter_mut().enumerate() {
        let lo = _mm256_maskz_loadu_ps(g.mask[i][k], base.wrapping_offset(g.off[i][k]));
        let hi = _mm256_maskz_loadu_ps(g.mask[i][k + 8], base.wrapping_offset(g.off[i][k + 8]));
        *zk = _mm512_insertf32x8::<1>(_mm512_castps256_ps512(lo), hi);
    }
    let c = transpose8x8_halves(z);
    let mut row = [Z::ZERO; AMAX];
    for (j, rj) in row.iter_mut().enumerate().take(K::AW) {
        *rj = Z(c[j]);
    }
    <K::C as Kind>::bt::<Z>(row)
}

/// An 8 × 8 transpose within each 256-bit half: output `j` holds element `j` of every input
/// row, the low halves' in its low half and the high halves' in its high half (4 × 4
/// transposes within 128-bit lanes, as the AVX2 transpose does, then one two-source permute
/// for its swap of 128-bit halves).
///
/// # Safety
/// AVX-512F.
#[inline(always)]
unsafe fn transpose8x8_halves(r: [__m512; 8]) -> [__m512; 8] {
    let u = transpose4_lanes([r[0], r[1], r[2], r[3]]);
    let v = transpose4_lanes([r[4], r[5], r[6], r[7]]);
    // Per half, [a.lo, b.lo] and [a.hi, b.hi] of its 128-bit lanes (lanes 0, 1 | 2, 3).
    let lo = _mm512_setr_epi32(0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27);
    let hi = _mm512_setr_epi32(4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31);
    std::array::from_fn(|j| {
        let (a, b) = (u[j % 4], v[j % 4]);
        _mm512_permutex2var_ps(a, if j < 4 { lo } else { hi }, b)
    })
}

/// Where the 16 tiles of one group write their 4-wide output rows: per lane the offset of the
/// tile's top-left output from channel 0's first element, and per output row and lane the bit
/// mask of the columns inside the plane (clear for rows past it and lanes past the last tile).
/// `whole`: every lane is a whole tile, so plain stores.
pub(super) struct OutGroup16 {
    pub off: [isize; LANES16],
    pub mask: [[u8; LANES16]; 4],
    pub whole: bool,
}

/// Output transform `A_rᵀ m A_c` of one channel of a group of 16 tiles whose output tiles are
/// 4 wide: `m[ξ]` is the 16-float vector at `src + ξ · xi_stride`; results go to the channel
/// plane at `y` (row stride `ow`) as [`OutGroup16`] says, one 4-float store per tile row after
/// a 4 × 4 transpose within each 128-bit lane.
///
/// # Safety
/// AVX-512F, VL and DQ; `src + ξ · xi_stride` readable for 16 floats for every ξ < T; every
/// output element whose mask bit is set inside the memory at `y`.
#[inline(always)]
pub(super) unsafe fn output_group16<K: Shape>(
    src: *const f32,
    xi_stride: usize,
    y: *mut f32,
    ow: usize,
    g: &OutGroup16,
) {
    debug_assert_eq!(K::MW, 4);
    let t = [
        output_row16::<K>(src, xi_stride, 0),
        output_row16::<K>(src, xi_stride, 1),
        output_row16::<K>(src, xi_stride, 2),
        output_row16::<K>(src, xi_stride, 3),
        output_row16::<K>(src, xi_stride, 4),
        output_row16::<K>(src, xi_stride, 5),
    ];
    let col =
        |j: usize| <K::R as Kind>::at::<Z>([t[0][j], t[1][j], t[2][j], t[3][j], t[4][j], t[5][j]]);
    let cols: [[Z; AMAX]; 4] = [col(0), col(1), col(2), col(3)];
    #[allow(clippy::needless_range_loop)] // r indexes the inner arrays of cols
    for r in 0..K::MH {
        // u_k's 128-bit lane L holds row r of tile 4L + k.
        let u = transpose4_lanes([cols[0][r].0, cols[1][r].0, cols[2][r].0, cols[3][r].0]);
        let ro = (r * ow) as isize;
        for (k, uk) in u.iter().enumerate() {
            let parts = [
                _mm512_castps512_ps128(*uk),
                _mm512_extractf32x4_ps::<1>(*uk),
                _mm512_extractf32x4_ps::<2>(*uk),
                _mm512_extractf32x4_ps::<3>(*uk),
            ];
            for (l4, part) in parts.into_iter().enumerate() {
                let lane = 4 * l4 + k;
                let p = y.wrapping_offset(g.off[lane] + ro);
                if g.whole {
                    _mm_storeu_ps(p, part);
                } else {
                    _mm_mask_storeu_ps(p, g.mask[r][lane], part);
                }
            }
        }
    }
}

/// Row `i` of the group's GEMM outputs through the row pass `A_cᵀ` (zero past αh).
///
/// # Safety
/// As [`output_group16`].
#[inline(always)]
unsafe fn output_row16<K: Shape>(src: *const f32, xi_stride: usize, i: usize) -> [Z; AMAX] {
    if i >= K::AH {
        return [Z::ZERO; AMAX];
    }
    let mut row = [Z::ZERO; AMAX];
    for (j, rj) in row.iter_mut().enumerate().take(K::AW) {
        *rj = Z(_mm512_loadu_ps(src.add((i * K::AW + j) * xi_stride)));
    }
    <K::C as Kind>::at::<Z>(row)
}

/// A 4 × 4 transpose within each 128-bit lane: lane `L` of output `k` holds element `4L + k`
/// of the four inputs.
///
/// # Safety
/// AVX-512F.
#[inline(always)]
unsafe fn transpose4_lanes(c: [__m512; 4]) -> [__m512; 4] {
    let t0 = _mm512_unpacklo_ps(c[0], c[1]);
    let t1 = _mm512_unpackhi_ps(c[0], c[1]);
    let t2 = _mm512_unpacklo_ps(c[2], c[3]);
    let t3 = _mm512_unpackhi_ps(c[2], c[3]);
    [
        _mm512_shuffle_ps::<0x44>(t0, t2),
        _mm512_shuffle_ps::<0xEE>(t0, t2),
        _mm512_shuffle_ps::<0x44>(t1, t3),
        _mm512_shuffle_ps::<0xEE>(t1, t3),
    ]
}
