//! Packing between an image and its column matrix (im2col) and back (col2im, adding).
//!
//! Column matrix layout: row `r = (ci * kh + ky) * kw + kx` (the weight's inner order),
//! column `t = (oy - oy0) * out_w + ox` over a tile of whole output rows `oy0..oy1`,
//! row-major with row length `(oy1 - oy0) * out_w`. These loops are where per-ISA packing
//! code goes later; the drivers in `conv` do not depend on how they are written.

use crate::Conv2dGeom;

/// Output columns `ox` whose input column `ox*sw + kx - pw` lies in `0..w`, as `lo..hi`.
#[inline]
pub(crate) fn valid_ox(g: &Conv2dGeom, ow: usize, kx: usize) -> (usize, usize) {
    let (sw, pw, w) = (g.sw as isize, g.pw as isize, g.w as isize);
    let off = kx as isize - pw; // ix = ox*sw + off
    let ceil_div = |a: isize, b: isize| -> isize { (a + b - 1).div_euclid(b) };
    let lo = ceil_div(-off, sw).clamp(0, ow as isize);
    let hi = ceil_div(w - off, sw).clamp(lo, ow as isize);
    (lo as usize, hi as usize)
}

/// Input row of output row `oy` under kernel row `ky`, if inside the image.
#[inline]
pub(crate) fn input_row(g: &Conv2dGeom, oy: usize, ky: usize) -> Option<usize> {
    let iy = (oy * g.sh + ky) as isize - g.ph as isize;
    (iy >= 0 && (iy as usize) < g.h).then_some(iy as usize)
}

/// Fills `col` (rows `r0..r1` of the column matrix, tile `oy0..oy1`) from one image
/// `x_img: [c_in, h, w]`. Every element of `col[..(r1-r0)*tile_len]` is written.
pub(crate) fn im2col(
    g: &Conv2dGeom,
    x_img: &[f32],
    rows: (usize, usize),
    oys: (usize, usize),
    col: &mut [f32],
) {
    let ow = g.out_w();
    let (r0, r1) = rows;
    let (oy0, oy1) = oys;
    let tl = (oy1 - oy0) * ow;
    let plane = g.h * g.w;
    for r in r0..r1 {
        let ci = r / (g.kh * g.kw);
        let ky = (r / g.kw) % g.kh;
        let kx = r % g.kw;
        let (lo, hi) = valid_ox(g, ow, kx);
        let src_plane = &x_img[ci * plane..][..plane];
        let dst_rows = &mut col[(r - r0) * tl..][..tl];
        for (oy, dst) in (oy0..oy1).zip(dst_rows.chunks_exact_mut(ow)) {
            let Some(iy) = input_row(g, oy, ky) else {
                dst.fill(0.0);
                continue;
            };
            let src = &src_plane[iy * g.w..][..g.w];
            dst[..lo].fill(0.0);
            dst[hi..].fill(0.0);
            if lo < hi {
                let ix0 = lo * g.sw + kx - g.pw;
                if g.sw == 1 {
                    dst[lo..hi].copy_from_slice(&src[ix0..ix0 + (hi - lo)]);
                } else {
                    for (d, s) in dst[lo..hi].iter_mut().zip(src[ix0..].iter().step_by(g.sw)) {
                        *d = *s;
                    }
                }
            }
        }
    }
}

/// Input rows `lo..hi` that output rows `oy0..oy1` read, clipped to the image.
pub(crate) fn footprint_rows(g: &Conv2dGeom, oy0: usize, oy1: usize) -> (usize, usize) {
    let lo = (oy0 * g.sh) as isize - g.ph as isize;
    let hi = ((oy1 - 1) * g.sh + g.kh) as isize - g.ph as isize;
    let lo = lo.clamp(0, g.h as isize) as usize;
    let hi = hi.clamp(lo as isize, g.h as isize) as usize;
    (lo, hi)
}

/// Adds the column-matrix rows of input channel `ci` (tile `oy0..oy1`, all `c_in*kh*kw`
/// rows present in `col`) into `band`, which holds input rows `band_lo..` of that channel's
/// plane. The band must cover the tile's footprint.
pub(crate) fn col2im_add_channel(
    g: &Conv2dGeom,
    col: &[f32],
    ci: usize,
    oys: (usize, usize),
    band: &mut [f32],
    band_lo: usize,
) {
    let ow = g.out_w();
    let (oy0, oy1) = oys;
    let tl = (oy1 - oy0) * ow;
    for ky in 0..g.kh {
        for kx in 0..g.kw {
            let r = (ci * g.kh + ky) * g.kw + kx;
            let (lo, hi) = valid_ox(g, ow, kx);
            if lo >= hi {
                continue;
            }
            let src_rows = &col[r * tl..][..tl];
            for (oy, src) in (oy0..oy1).zip(src_rows.chunks_exact(ow)) {
                let Some(iy) = input_row(g, oy, ky) else {
                    continue;
                };
                let dst = &mut band[(iy - band_lo) * g.w..][..g.w];
                let ix0 = lo * g.sw + kx - g.pw;
                if g.sw == 1 {
                    for (d, s) in dst[ix0..ix0 + (hi - lo)].iter_mut().zip(&src[lo..hi]) {
                        *d += *s;
                    }
                } else {
                    for (d, s) in dst[ix0..].iter_mut().step_by(g.sw).zip(&src[lo..hi]) {
                        *d += *s;
                    }
                }
            }
        }
    }
}
