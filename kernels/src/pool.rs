//! Max pooling with argmax (PyTorch CPU tie rule) and global average pooling, parallel
//! over `(image, channel)` planes.

use crate::geom::{Pool2dGeom, NO_ARGMAX};
use rayon::prelude::*;

/// Clipped input range `lo..hi` of a window starting at `o*s - p` of size `k`.
#[inline]
fn window(o: usize, k: usize, s: usize, p: usize, len: usize) -> (usize, usize) {
    let start = (o * s) as isize - p as isize;
    let lo = start.clamp(0, len as isize) as usize;
    let hi = (start + k as isize).clamp(lo as isize, len as isize) as usize;
    (lo, hi)
}

/// `y` = window maxima, `argmax` = index of each winner within its `h*w` plane.
///
/// Ties follow PyTorch's CPU kernel exactly: the window is scanned row-major, padding never
/// wins, the index starts at the first in-image pixel with a running max of `-inf`, and a
/// value replaces the running max when it is strictly greater or is NaN. So the first of
/// equal maxima wins, and a NaN output points at the window's last NaN. A window wholly in
/// the padding yields `-inf` and [`NO_ARGMAX`].
pub fn maxpool2d_forward(g: &Pool2dGeom, x: &[f32], y: &mut [f32], argmax: &mut [u32]) {
    g.check_lens(x.len(), y.len(), ["x", "y"]);
    assert_eq!(argmax.len(), y.len(), "maxpool2d: argmax must match y");
    if y.is_empty() {
        return;
    }
    let (oh, ow) = (g.out_h(), g.out_w());
    let plane = g.h * g.w;
    #[cfg(target_arch = "x86_64")]
    let simd = g.k == 3 && g.s == 2 && crate::micro::simd_ok();
    #[cfg(not(target_arch = "x86_64"))]
    let simd = false;
    y.par_chunks_mut(oh * ow)
        .zip(argmax.par_chunks_mut(oh * ow))
        .enumerate()
        .for_each(|(pl, (ys, am))| {
            let xs = &x[pl * plane..][..plane];
            for oy in 0..oh {
                let (iy0, iy1) = window(oy, g.k, g.s, g.p, g.h);
                // The ResNet stem's 3×3 / 2 pool, 8 outputs per step (all but the windows
                // starting left of the image).
                let (v0, v1) = if simd && iy1 > iy0 {
                    // SAFETY: AVX2 is present (`simd`), k = 3, s = 2 (checked with it), and
                    // rows iy0..iy1 are the window's rows inside the plane.
                    unsafe {
                        max3s2_row_avx2(
                            g,
                            xs,
                            iy0,
                            iy1,
                            &mut ys[oy * ow..][..ow],
                            &mut am[oy * ow..][..ow],
                        )
                    }
                } else {
                    (0, 0)
                };
                for ox in 0..ow {
                    if (v0..v1).contains(&ox) {
                        continue;
                    }
                    let (ix0, ix1) = window(ox, g.k, g.s, g.p, g.w);
                    let mut best = f32::NEG_INFINITY;
                    let mut idx = NO_ARGMAX;
                    if iy0 < iy1 && ix0 < ix1 {
                        idx = (iy0 * g.w + ix0) as u32;
                        for iy in iy0..iy1 {
                            let row = &xs[iy * g.w..][..g.w];
                            for (ix, &v) in row.iter().enumerate().take(ix1).skip(ix0) {
                                if v > best || v.is_nan() {
                                    best = v;
                                    idx = (iy * g.w + ix) as u32;
                                }
                            }
                        }
                    }
                    ys[oy * ow + ox] = best;
                    am[oy * ow + ox] = idx;
                }
            }
        });
}

/// The outputs `ox0..` of one row of a 3×3 / 2 max-pool whose window rows are
/// `iy0..iy1` (clipped to the image), 8 at a time: the scalar kernel's row-major scan
/// (strictly greater or NaN replaces) as compares and blends on 8 lanes, so the same values and
/// indices. `ox0` is the first output whose window starts inside the image (the caller does
/// the outputs before it and those whose window starts past the right edge); windows that
/// cross the right edge read `-inf` past it, which never replaces, as the scalar kernel skips
/// those columns. Returns the range of outputs written.
///
/// # Safety
/// The CPU must support AVX2; `g.k == 3`, `g.s == 2`, and rows `iy0..iy1` inside the plane.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn max3s2_row_avx2(
    g: &Pool2dGeom,
    xs: &[f32],
    iy0: usize,
    iy1: usize,
    ys: &mut [f32],
    am: &mut [u32],
) -> (usize, usize) {
    use core::arch::x86_64::*;
    let ow = ys.len();
    let ox0 = g.p.div_ceil(2);
    let mut ox = ox0;
    // A step of 8 outputs reads 18 floats from its window start in each row.
    let block = |rows: &[&[f32]], ix0: usize| -> (__m256, __m256i) {
        let lane2 = _mm256_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14);
        let mut best = _mm256_set1_ps(f32::NEG_INFINITY);
        let mut idx = _mm256_add_epi32(_mm256_set1_epi32((iy0 * g.w + ix0) as i32), lane2);
        for (r, row) in rows.iter().enumerate() {
            let iy = iy0 + r;
            let row = &row[..18];
            for dx in 0..3 {
                // SAFETY: dx + 16 ≤ 18 floats of `row` are read; AVX2 is present (contract).
                let (lo, hi) = unsafe {
                    (
                        _mm256_loadu_ps(row.as_ptr().add(dx)),
                        _mm256_loadu_ps(row.as_ptr().add(dx + 8)),
                    )
                };
                // Even elements of lo:hi, in order: x[ix0 + dx + 2l] for l = 0..8.
                let ev = _mm256_shuffle_ps::<0b10_00_10_00>(lo, hi);
                let v =
                    _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(ev)));
                let take = _mm256_or_ps(
                    _mm256_cmp_ps::<_CMP_GT_OQ>(v, best),
                    _mm256_cmp_ps::<_CMP_UNORD_Q>(v, v),
                );
                best = _mm256_blendv_ps(best, v, take);
                let cand = _mm256_add_epi32(_mm256_set1_epi32((iy * g.w + ix0 + dx) as i32), lane2);
                idx = _mm256_castps_si256(_mm256_blendv_ps(
                    _mm256_castsi256_ps(idx),
                    _mm256_castsi256_ps(cand),
                    take,
                ));
            }
        }
        (best, idx)
    };
    let nrows = iy1 - iy0;
    while ox + 8 <= ow && 2 * ox - g.p + 18 <= g.w {
        let ix0 = 2 * ox - g.p;
        let rows: [&[f32]; 3] = std::array::from_fn(|r| {
            let iy = iy0 + r.min(nrows - 1);
            &xs[iy * g.w + ix0..][..18]
        });
        let (best, idx) = block(&rows[..nrows], ix0);
        // SAFETY: ox + 8 ≤ ow = ys.len() = am.len().
        unsafe {
            _mm256_storeu_ps(ys.as_mut_ptr().add(ox), best);
            _mm256_storeu_si256(am.as_mut_ptr().add(ox) as *mut __m256i, idx);
        }
        ox += 8;
    }
    // The last outputs whose window starts inside the image (with padding 2 or more, later
    // ones lie wholly in it: the caller's): rows copied with -inf past the right edge.
    let ox_end = ow.min((g.w + g.p).div_ceil(2));
    while ox < ox_end {
        let ix0 = 2 * ox - g.p;
        let n = (g.w - ix0).min(18);
        let mut pad = [[f32::NEG_INFINITY; 18]; 3];
        for (r, pr) in pad.iter_mut().enumerate().take(nrows) {
            pr[..n].copy_from_slice(&xs[(iy0 + r) * g.w + ix0..][..n]);
        }
        let rows: [&[f32]; 3] = [&pad[0], &pad[1], &pad[2]];
        let (best, idx) = block(&rows[..nrows], ix0);
        let (mut bv, mut iv) = ([0.0f32; 8], [0u32; 8]);
        // SAFETY: both buffers hold 8 lanes.
        unsafe {
            _mm256_storeu_ps(bv.as_mut_ptr(), best);
            _mm256_storeu_si256(iv.as_mut_ptr() as *mut __m256i, idx);
        }
        let lanes = (ox_end - ox).min(8);
        ys[ox..ox + lanes].copy_from_slice(&bv[..lanes]);
        am[ox..ox + lanes].copy_from_slice(&iv[..lanes]);
        ox += lanes;
    }
    (ox0, ox)
}

/// The larger of two values, NaN if either is: the argmax scan's "strictly greater or NaN
/// replaces" as a commutative select.
#[inline(always)]
fn max_nan(a: f32, b: f32) -> f32 {
    if b > a || b.is_nan() {
        b
    } else {
        a
    }
}

/// Planes per rayon task of [`maxpool2d_forward_values`] (a 16×22 output plane is ~1 µs).
const POOL_MIN_PLANES: usize = 16;

/// [`maxpool2d_forward`]'s maxima without the winners (inference has no backward): each
/// output row is the maximum over the window's rows, column by column, then over each
/// window's columns of that row, with padding as `-inf`. The same values as
/// [`maxpool2d_forward`] (a NaN in a window gives NaN; of equal maxima, zeros of both signs
/// compare equal, so such a window may give either sign), in about a third of its time on the
/// ResNet stem (no index bookkeeping, two short passes the compiler vectorises).
pub fn maxpool2d_forward_values(g: &Pool2dGeom, x: &[f32], y: &mut [f32]) {
    g.check_lens(x.len(), y.len(), ["x", "y"]);
    if y.is_empty() {
        return;
    }
    let (oh, ow) = (g.out_h(), g.out_w());
    let plane = g.h * g.w;
    // Padded row: p cells of -inf, the w column maxima, then -inf up to the last window's end.
    let padded = (ow - 1) * g.s + g.k;
    let buf_len = padded.max(g.p + g.w);
    #[cfg(target_arch = "x86_64")]
    let avx2 = crate::micro::simd_ok();
    y.par_chunks_mut(oh * ow)
        .enumerate()
        .with_min_len(POOL_MIN_PLANES)
        .for_each_init(
            || vec![f32::NEG_INFINITY; buf_len],
            |buf, (pl, ys)| {
                let xs = &x[pl * plane..][..plane];
                #[cfg(target_arch = "x86_64")]
                if avx2 {
                    #[target_feature(enable = "avx2")]
                    unsafe fn plane_avx2(
                        g: &Pool2dGeom,
                        xs: &[f32],
                        buf: &mut [f32],
                        ys: &mut [f32],
                    ) {
                        pool_plane_values(g, xs, buf, ys)
                    }
                    // SAFETY: AVX2 is present (checked above); the body is safe code.
                    unsafe { plane_avx2(g, xs, buf, ys) };
                    return;
                }
                pool_plane_values(g, xs, buf, ys)
            },
        );
}

/// One plane of [`maxpool2d_forward_values`]; `buf` holds the padded row, `-inf` outside the
/// image's columns. Inlined into an AVX2 copy where the CPU has it (the same values: selects
/// and compares only).
#[inline(always)]
fn pool_plane_values(g: &Pool2dGeom, xs: &[f32], buf: &mut [f32], ys: &mut [f32]) {
    let ow = g.out_w();
    for (oy, yrow) in ys.chunks_exact_mut(ow).enumerate() {
        let (iy0, iy1) = window(oy, g.k, g.s, g.p, g.h);
        let cols = &mut buf[g.p..g.p + g.w];
        if iy0 == iy1 {
            cols.fill(f32::NEG_INFINITY);
        } else {
            cols.copy_from_slice(&xs[iy0 * g.w..][..g.w]);
            for iy in iy0 + 1..iy1 {
                for (c, &v) in cols.iter_mut().zip(&xs[iy * g.w..][..g.w]) {
                    *c = max_nan(*c, v);
                }
            }
        }
        let b = &buf[..];
        if g.k == 3 && g.s == 2 {
            // The stem's pool: three fixed reads per output.
            for (ox, o) in yrow.iter_mut().enumerate() {
                *o = max_nan(max_nan(b[2 * ox], b[2 * ox + 1]), b[2 * ox + 2]);
            }
        } else {
            for (ox, o) in yrow.iter_mut().enumerate() {
                let win = &b[ox * g.s..ox * g.s + g.k];
                *o = win.iter().fold(f32::NEG_INFINITY, |m, &v| max_nan(m, v));
            }
        }
    }
}

/// `dx[argmax] += dy` per plane, in output order (as PyTorch); `dx` is overwritten.
pub fn maxpool2d_backward(g: &Pool2dGeom, dy: &[f32], argmax: &[u32], dx: &mut [f32]) {
    g.check_lens(dx.len(), dy.len(), ["dx", "dy"]);
    assert_eq!(argmax.len(), dy.len(), "maxpool2d: argmax must match dy");
    let plane = g.h * g.w;
    if dx.is_empty() {
        return;
    }
    let ohw = g.out_h() * g.out_w();
    dx.par_chunks_mut(plane)
        .zip(dy.par_chunks(ohw).zip(argmax.par_chunks(ohw)))
        .for_each(|(dxs, (dys, am))| {
            dxs.fill(0.0);
            for (&d, &a) in dys.iter().zip(am) {
                if a != NO_ARGMAX {
                    dxs[a as usize] += d;
                }
            }
        });
}

/// Planes per rayon task for global average pooling (each plane is small).
const AVG_MIN_PLANES: usize = 64;

/// `y[b, ch] = mean(x[b, ch, :])`, `x: [n, c, hw]`, `y: [n, c]`. Panics if `hw == 0`.
pub fn global_avgpool_forward(n: usize, c: usize, hw: usize, x: &[f32], y: &mut [f32]) {
    assert_eq!(x.len(), n * c * hw, "global_avgpool: x has wrong length");
    assert_eq!(y.len(), n * c, "global_avgpool: y has wrong length");
    if y.is_empty() {
        return;
    }
    assert!(hw > 0, "global_avgpool: empty planes");
    let inv = 1.0 / hw as f32;
    y.par_iter_mut()
        .zip(x.par_chunks(hw))
        .with_min_len(AVG_MIN_PLANES)
        .for_each(|(yv, xs)| *yv = sum_lanes(xs) * inv);
}

/// f32 sum in 8 independent lanes (vectorisable, and more accurate than one running sum).
fn sum_lanes(xs: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let chunks = xs.chunks_exact(8);
    let tail = chunks.remainder();
    for ch in chunks {
        for (l, v) in lanes.iter_mut().zip(ch) {
            *l += *v;
        }
    }
    let mut s = lanes.iter().sum::<f32>();
    for v in tail {
        s += *v;
    }
    s
}

/// `dx[b, ch, :] = dy[b, ch] / hw`; `dx` is overwritten.
pub fn global_avgpool_backward(n: usize, c: usize, hw: usize, dy: &[f32], dx: &mut [f32]) {
    assert_eq!(dy.len(), n * c, "global_avgpool: dy has wrong length");
    assert_eq!(dx.len(), n * c * hw, "global_avgpool: dx has wrong length");
    if dx.is_empty() {
        return;
    }
    let inv = 1.0 / hw as f32;
    dx.par_chunks_mut(hw)
        .zip(dy.par_iter())
        .with_min_len(AVG_MIN_PLANES)
        .for_each(|(dxs, &d)| dxs.fill(d * inv));
}
