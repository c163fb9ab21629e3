//! AVX code for the Winograd data transforms. Moving values between "one vector per tile row"
//! and "one vector per tile column" is what LLVM does badly from the lane-wise code (element
//! inserts, blends and stack round trips), so those moves are written out here as register
//! transposes; the forward and backward-data transforms run whole here on [`Y`] registers
//! (the same 1-D transform code as the scalar path, so the same bits), with masked loads and
//! stores at the plane's edges instead of per-lane branches.

use super::transform::{Kind, Lin, Shape, AMAX, LANES, V};
// 4 × 4 transposes within each 128-bit half (used both ways: 4 column vectors of 8 lanes to
// per-lane 4-float rows, lane k low and k + 4 high, and back).
use crate::micro::avx2::transpose4_halves;
use core::arch::x86_64::*;

/// `[f(args, 0), .., f(args, 5)]`, the AMAX rows of a tile, as six calls rather than a loop
/// over a zeroed array: LLVM then keeps the rows in registers or plain spills instead of
/// zero-filling a 1152-byte tile per call.
macro_rules! six_rows {
    ($f:ident::<$k:ty>($($arg:expr),*)) => {
        [
            $f::<$k>($($arg),*, 0),
            $f::<$k>($($arg),*, 1),
            $f::<$k>($($arg),*, 2),
            $f::<$k>($($arg),*, 3),
            $f::<$k>($($arg),*, 4),
            $f::<$k>($($arg),*, 5),
        ]
    };
}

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

/// Lane `l`'s 4 floats from `src[l]` (one tile row of channel `l`), returned as 4 column
/// vectors `out[c][l]`.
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
    let c = transpose4_halves(y);
    let mut out = [[0.0f32; 8]; 4];
    for (d, v) in out.iter_mut().zip(c) {
        _mm256_storeu_ps(d.as_mut_ptr(), v);
    }
    out
}

/// One lane vector held in a ymm register, for the transforms' arithmetic on the AVX paths.
/// Only built from AVX loads (or [`Lin::ZERO`]) inside the AVX2 + FMA dispatch, so its
/// operations always run on a CPU with AVX. The same IEEE operations as [`V`]'s lane loops
/// (no FMA), hence the same bits.
#[derive(Clone, Copy)]
#[repr(transparent)]
pub(super) struct Y(__m256);

impl Lin for Y {
    // SAFETY: `__m256` is 8 f32s; all-zero bits are 0.0 in every lane.
    const ZERO: Y = Y(unsafe { std::mem::transmute::<[f32; 8], __m256>([0.0; 8]) });
    #[inline(always)]
    fn add(self, o: Y) -> Y {
        // SAFETY: AVX is present wherever a `Y` exists (see the type).
        Y(unsafe { _mm256_add_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn sub(self, o: Y) -> Y {
        // SAFETY: as above.
        Y(unsafe { _mm256_sub_ps(self.0, o.0) })
    }
    #[inline(always)]
    fn scale(self, k: f32) -> Y {
        // SAFETY: as above.
        Y(unsafe { _mm256_mul_ps(_mm256_set1_ps(k), self.0) })
    }
    #[inline(always)]
    fn neg(self) -> Y {
        // SAFETY: as above. Flipping the sign bit is what scalar negation does.
        Y(unsafe { _mm256_xor_ps(self.0, _mm256_set1_ps(-0.0)) })
    }
}

/// Where the [`LANES`] tiles of one group read their input windows: for window row `i` and
/// lane `l`, the offset of the row's first column from the channel plane's first element
/// (which may lie in the padding), and the mask of the columns to load. Rows outside the image,
/// columns outside it or past α, and lanes past the last tile have mask 0: they read as zero
/// without touching memory.
pub(super) struct InGroup {
    pub off: [[isize; LANES]; AMAX],
    pub mask: [[[i32; LANES]; LANES]; AMAX],
}

/// Input transform `B_rᵀ d B_c` of one channel of a group of [`LANES`] tiles, read from the
/// channel plane at `base` as `g` describes, written as 8-float vectors (one per ξ, lane =
/// tile) to `dst + ξ · xi_stride`. Each window row is 8 masked loads and one 8 × 8 register
/// transpose; the row pass runs on it at once, the column pass one column at a time, so the
/// values stay in registers (no tile array zeroed and copied through memory).
///
/// # Safety
/// AVX2 + FMA; every unmasked element of `g` must be readable at `base`; `dst + ξ ·
/// xi_stride` must be writable for 8 floats for every ξ < T.
#[inline(always)]
pub(super) unsafe fn input_group<K: Shape>(
    base: *const f32,
    g: &InGroup,
    dst: *mut f32,
    xi_stride: usize,
) {
    let aw = K::AW;
    let t = six_rows!(input_row::<K>(base, g));
    #[allow(clippy::needless_range_loop)] // j indexes the inner arrays of t
    for j in 0..aw {
        let col = [t[0][j], t[1][j], t[2][j], t[3][j], t[4][j], t[5][j]];
        let o = <K::R as Kind>::bt::<Y>(col);
        for (k, ok) in o.iter().enumerate().take(K::AH) {
            _mm256_storeu_ps(dst.add((k * aw + j) * xi_stride), ok.0);
        }
    }
}

/// Window row `i` of the group's tiles through the row pass `B_cᵀ` (zero past αh).
///
/// # Safety
/// As [`input_group`].
#[inline(always)]
unsafe fn input_row<K: Shape>(base: *const f32, g: &InGroup, i: usize) -> [Y; AMAX] {
    if i >= K::AH {
        return [Y::ZERO; AMAX];
    }
    let mut r = [_mm256_setzero_ps(); 8];
    for (l, rl) in r.iter_mut().enumerate() {
        let m = _mm256_loadu_si256(g.mask[i][l].as_ptr() as *const __m256i);
        *rl = _mm256_maskload_ps(base.wrapping_offset(g.off[i][l]), m);
    }
    let c = crate::micro::avx2::transpose8x8(r);
    let mut row = [Y::ZERO; AMAX];
    for (j, rj) in row.iter_mut().enumerate().take(K::AW) {
        *rj = Y(c[j]);
    }
    <K::C as Kind>::bt::<Y>(row)
}

/// Where the [`LANES`] tiles of one group write their 4-wide output rows: per lane the offset
/// of the tile's top-left output from channel 0's first element, and per output row and lane
/// the mask of the columns inside the plane (0 for rows past it and lanes past the last tile).
/// `whole`: every lane is a whole tile, so plain stores.
pub(super) struct OutGroup {
    pub off: [isize; LANES],
    pub mask: [[[i32; 4]; LANES]; 4],
    pub whole: bool,
}

/// Output transform `A_rᵀ m A_c` of one channel of a group of [`LANES`] tiles whose output
/// tiles are 4 wide: `m[ξ]` is the 8-float vector at `src + ξ · xi_stride`; results go to the
/// channel plane at `y` (row stride `ow`) as [`OutGroup`] says, one 4-float store per tile row
/// after an in-register transpose.
///
/// # Safety
/// AVX2 + FMA; `src + ξ · xi_stride` readable for 8 floats for every ξ < T; every unmasked
/// output element inside the memory at `y`.
#[inline(always)]
pub(super) unsafe fn output_group4<K: Shape>(
    src: *const f32,
    xi_stride: usize,
    y: *mut f32,
    ow: usize,
    g: &OutGroup,
) {
    debug_assert_eq!(K::MW, 4);
    let t = six_rows!(output_row::<K>(src, xi_stride));
    let cols: [[Y; AMAX]; 4] = [
        <K::R as Kind>::at::<Y>([t[0][0], t[1][0], t[2][0], t[3][0], t[4][0], t[5][0]]),
        <K::R as Kind>::at::<Y>([t[0][1], t[1][1], t[2][1], t[3][1], t[4][1], t[5][1]]),
        <K::R as Kind>::at::<Y>([t[0][2], t[1][2], t[2][2], t[3][2], t[4][2], t[5][2]]),
        <K::R as Kind>::at::<Y>([t[0][3], t[1][3], t[2][3], t[3][3], t[4][3], t[5][3]]),
    ];
    #[allow(clippy::needless_range_loop)] // r indexes the inner arrays of cols
    for r in 0..K::MH {
        // u_k holds lane k (low half) and lane k + 4 (high half).
        let u = transpose4_halves([cols[0][r].0, cols[1][r].0, cols[2][r].0, cols[3][r].0]);
        let ro = (r * ow) as isize;
        for (k, uk) in u.iter().enumerate() {
            let (lo, hi) = (_mm256_castps256_ps128(*uk), _mm256_extractf128_ps::<1>(*uk));
            let p = y.wrapping_offset(g.off[k] + ro);
            let q = y.wrapping_offset(g.off[k + 4] + ro);
            if g.whole {
                _mm_storeu_ps(p, lo);
                _mm_storeu_ps(q, hi);
            } else {
                let mp = _mm_loadu_si128(g.mask[r][k].as_ptr() as *const __m128i);
                let mq = _mm_loadu_si128(g.mask[r][k + 4].as_ptr() as *const __m128i);
                _mm_maskstore_ps(p, mp, lo);
                _mm_maskstore_ps(q, mq, hi);
            }
        }
    }
}

/// Row `i` of the group's GEMM outputs through the row pass `A_cᵀ` (zero past αh).
///
/// # Safety
/// As [`output_group4`].
#[inline(always)]
unsafe fn output_row<K: Shape>(src: *const f32, xi_stride: usize, i: usize) -> [Y; AMAX] {
    if i >= K::AH {
        return [Y::ZERO; AMAX];
    }
    let mut row = [Y::ZERO; AMAX];
    for (j, rj) in row.iter_mut().enumerate().take(K::AW) {
        *rj = Y(_mm256_loadu_ps(src.add((i * K::AW + j) * xi_stride)));
    }
    <K::C as Kind>::at::<Y>(row)
}

/// Backward-weight's `dM = A_r dY A_cᵀ` of one tile for [`LANES`] output channels (lane =
/// channel), from output tiles up to 4 wide: row `r` of lane `l` is read at `src[l] + r · ow`
/// under `mask[r][l]` (0 past the tile's width, past the plane, whose gradient the forward
/// dropped, and past the last channel); the T results go to `dst + ξ · xi_stride` as 8-float
/// vectors.
///
/// # Safety
/// AVX2 + FMA; every unmasked element readable; `dst + ξ · xi_stride` writable for 8 floats
/// for every ξ < T.
#[inline(always)]
pub(super) unsafe fn adjoint_group4<K: Shape>(
    src: &[*const f32; LANES],
    ow: usize,
    mask: &[[[i32; 4]; LANES]; 4],
    dst: *mut f32,
    xi_stride: usize,
) {
    debug_assert!(K::MW <= 4 && K::MH <= 4);
    let t = [
        adjoint_row::<K>(src, ow, mask, 0),
        adjoint_row::<K>(src, ow, mask, 1),
        adjoint_row::<K>(src, ow, mask, 2),
        adjoint_row::<K>(src, ow, mask, 3),
    ];
    let aw = K::AW;
    #[allow(clippy::needless_range_loop)] // j indexes the inner arrays of t
    for j in 0..aw {
        let col = [t[0][j], t[1][j], t[2][j], t[3][j], Y::ZERO, Y::ZERO];
        let o = <K::R as Kind>::a::<Y>(col);
        for (k, ok) in o.iter().enumerate().take(K::AH) {
            _mm256_storeu_ps(dst.add((k * aw + j) * xi_stride), ok.0);
        }
    }
}

/// Output row `r` of the tile's dY in all lanes, through the row pass `A_c` (zero past mh).
///
/// # Safety
/// As [`adjoint_group4`].
#[inline(always)]
unsafe fn adjoint_row<K: Shape>(
    src: &[*const f32; LANES],
    ow: usize,
    mask: &[[[i32; 4]; LANES]; 4],
    r: usize,
) -> [Y; AMAX] {
    if r >= K::MH {
        return [Y::ZERO; AMAX];
    }
    // y_k: lane k in the low half, lane k + 4 in the high half; then a 4 × 4 transpose per
    // half gives the 4 column vectors.
    let mut y = [_mm256_setzero_ps(); 4];
    for (k, yk) in y.iter_mut().enumerate() {
        let lo = load4(src[k].wrapping_add(r * ow), &mask[r][k]);
        let hi = load4(src[k + 4].wrapping_add(r * ow), &mask[r][k + 4]);
        *yk = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(lo), hi);
    }
    let c = transpose4_halves(y);
    let row = [Y(c[0]), Y(c[1]), Y(c[2]), Y(c[3]), Y::ZERO, Y::ZERO];
    <K::C as Kind>::a::<Y>(row)
}

/// 4 floats at `p` under `mask` (masked-off lanes read as zero without touching memory).
///
/// # Safety
/// AVX; the unmasked elements readable.
#[inline(always)]
unsafe fn load4(p: *const f32, mask: &[i32; 4]) -> __m128 {
    _mm_maskload_ps(p, _mm_loadu_si128(mask.as_ptr() as *const __m128i))
}

/// Weight transform `U = G_r g G_cᵀ` of one input channel for [`LANES`] output channels (lane
/// = output channel): the kernel of lane `l < lanes` is the 9 floats at `kern + l · s_co`
/// (other lanes zero), read forwards or, for a `flipped` kernel, backwards; multiplied by
/// `scale` when given; the T results go to `dst + ξ · xi_stride`.
///
/// # Safety
/// AVX2 + FMA; the 9 floats of every lane below `lanes` readable; `dst + ξ · xi_stride`
/// writable for 8 floats for every ξ < T.
#[inline(always)]
pub(super) unsafe fn weight_group<K: Shape>(
    kern: *const f32,
    s_co: usize,
    lanes: usize,
    flipped: bool,
    scale: Option<__m256>,
    dst: *mut f32,
    xi_stride: usize,
) {
    let taps = load_kernels(kern, s_co, lanes);
    let tap = |k: usize| {
        let raw = taps[if flipped { 8 - k } else { k }];
        match scale {
            Some(s) => Y(_mm256_mul_ps(raw, s)),
            None => Y(raw),
        }
    };
    let z = Y::ZERO;
    let t = [
        <K::C as Kind>::g::<Y>([tap(0), tap(1), tap(2), z, z, z]),
        <K::C as Kind>::g::<Y>([tap(3), tap(4), tap(5), z, z, z]),
        <K::C as Kind>::g::<Y>([tap(6), tap(7), tap(8), z, z, z]),
    ];
    let aw = K::AW;
    #[allow(clippy::needless_range_loop)] // j indexes the inner arrays of t
    for j in 0..aw {
        let o = <K::R as Kind>::g::<Y>([t[0][j], t[1][j], t[2][j], z, z, z]);
        for (i, oi) in o.iter().enumerate().take(K::AH) {
            _mm256_storeu_ps(dst.add((i * aw + j) * xi_stride), oi.0);
        }
    }
}

/// The 9 taps of up to 8 kernels (kernel `l` at `kern + l · s_co`, lanes from `lanes` on
/// zero) as 9 vectors, tap-major: each kernel's first 8 taps by one load, transposed in
/// registers, the ninth by scalar loads. (With one gather per tap, the whole transform took
/// 1.3–3.4 times as long on a Zen 5: docs/benchmarks.md.)
///
/// # Safety
/// AVX; the 9 floats of every lane below `lanes` readable.
#[inline(always)]
unsafe fn load_kernels(kern: *const f32, s_co: usize, lanes: usize) -> [__m256; 9] {
    let z = _mm256_setzero_ps();
    let r: [__m256; LANES] = std::array::from_fn(|l| match l < lanes {
        true => _mm256_loadu_ps(kern.add(l * s_co)),
        false => z,
    });
    let last: [f32; LANES] = std::array::from_fn(|l| match l < lanes {
        true => *kern.add(l * s_co + 8),
        false => 0.0,
    });
    let [t0, t1, t2, t3, t4, t5, t6, t7] = crate::micro::avx2::transpose8x8(r);
    [
        t0,
        t1,
        t2,
        t3,
        t4,
        t5,
        t6,
        t7,
        _mm256_loadu_ps(last.as_ptr()),
    ]
}
