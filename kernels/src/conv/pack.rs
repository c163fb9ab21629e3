//! Packing between NCHW images and the microkernel's panels, with no column matrix in between
//! (implicit im2col), and the scatter-add back (col2im) for backward-data.
//!
//! Column space: the output pixels of all images in order, `j = img * P + oy * out_w + ox`
//! (`P = out_h * out_w`), so one GEMM may span several small images. Row space of the column
//! matrix: `r = (ci * kh + ky) * kw + kx`, the weight's inner order. A range of columns is
//! walked as [`Seg`]ments, runs of pixels of one image row.

use crate::micro::Micro;
use crate::Conv2dGeom;

/// Pixels `ox0..ox0 + len` of row `oy` of image `img`, at columns `col..col + len`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Seg {
    pub img: usize,
    pub oy: usize,
    pub ox0: usize,
    pub len: usize,
    pub col: usize,
}

/// The row segments of columns `j0..j1` (into `out`, cleared first).
pub(crate) fn segments(g: &Conv2dGeom, j0: usize, j1: usize, out: &mut Vec<Seg>) {
    out.clear();
    let ow = g.out_w();
    let p = g.out_h() * ow;
    let mut j = j0;
    while j < j1 {
        let (img, q) = (j / p, j % p);
        let (oy, ox0) = (q / ow, q % ow);
        let len = (ow - ox0).min(j1 - j);
        out.push(Seg {
            img,
            oy,
            ox0,
            len,
            col: j,
        });
        j += len;
    }
}

/// Runs of columns `j0..j1` within one image: `(img, first pixel, len, col)`; each run is
/// contiguous in any `[n, c, P]` buffer (dy, y).
pub(crate) fn image_runs(
    p: usize,
    j0: usize,
    j1: usize,
) -> impl Iterator<Item = (usize, usize, usize, usize)> {
    let mut j = j0;
    std::iter::from_fn(move || {
        (j < j1).then(|| {
            let (img, q) = (j / p, j % p);
            let len = (p - q).min(j1 - j);
            let run = (img, q, len, j);
            j += len;
            run
        })
    })
}

/// Output columns `ox` whose input column `ox*sw + kx - pw` lies in `0..w`, as `lo..hi`.
pub(crate) fn valid_ox(g: &Conv2dGeom, kx: usize) -> (usize, usize) {
    let ow = g.out_w() as isize;
    let (sw, pw, w) = (g.sw as isize, g.pw as isize, g.w as isize);
    let off = kx as isize - pw; // ix = ox*sw + off
    let ceil_div = |a: isize, b: isize| -> isize { (a + b - 1).div_euclid(b) };
    let lo = ceil_div(-off, sw).clamp(0, ow);
    let hi = ceil_div(w - off, sw).clamp(lo, ow);
    (lo as usize, hi as usize)
}

/// Input row of output row `oy` under kernel row `ky`, if inside the image.
#[inline]
pub(crate) fn input_row(g: &Conv2dGeom, oy: usize, ky: usize) -> Option<usize> {
    let iy = (oy * g.sh + ky) as isize - g.ph as isize;
    (iy >= 0 && (iy as usize) < g.h).then_some(iy as usize)
}

/// `valid_ox` for every `kx`.
pub(crate) fn valid_ox_all(g: &Conv2dGeom) -> Vec<(usize, usize)> {
    (0..g.kw).map(|kx| valid_ox(g, kx)).collect()
}

/// Writes column-matrix row `(ci, ky, kx)` over segment `s` into `d[0..s.len]` (stride `ds`
/// between consecutive pixels): the input pixels the taps read, zero where they read padding.
#[inline]
#[allow(clippy::too_many_arguments)]
fn gather_row(
    g: &Conv2dGeom,
    x: &[f32],
    s: &Seg,
    ci: usize,
    ky: usize,
    kx: usize,
    (lo, hi): (usize, usize),
    d: &mut [f32],
    ds: usize,
) {
    let Some(iy) = input_row(g, s.oy, ky) else {
        (0..s.len).for_each(|t| d[t * ds] = 0.0);
        return;
    };
    let src = &x[((s.img * g.c_in + ci) * g.h + iy) * g.w..][..g.w];
    let (a, b) = (s.ox0, s.ox0 + s.len);
    let (vlo, vhi) = (lo.clamp(a, b), hi.clamp(a, b).max(lo.clamp(a, b)));
    for t in 0..vlo - a {
        d[t * ds] = 0.0;
    }
    for t in vhi - a..s.len {
        d[t * ds] = 0.0;
    }
    if vlo < vhi {
        let ix0 = vlo * g.sw + kx - g.pw;
        let n = vhi - vlo;
        let d = &mut d[(vlo - a) * ds..];
        if ds == 1 && g.sw == 1 {
            d[..n].copy_from_slice(&src[ix0..ix0 + n]);
        } else {
            for t in 0..n {
                d[t * ds] = src[ix0 + t * g.sw];
            }
        }
    }
}

/// B panels (`nr` columns wide, `kk = c_in*kh*kw` steps) of columns `j0..j1` of the column
/// matrix of `x`, read straight from the images: the forward GEMM's B operand.
pub(crate) fn pack_cols(
    g: &Conv2dGeom,
    nr: usize,
    x: &[f32],
    (j0, j1): (usize, usize),
    segs: &mut Vec<Seg>,
    out: &mut [f32],
) {
    let kk = g.c_in * g.kh * g.kw;
    let vox = valid_ox_all(g);
    for (q, c0) in (j0..j1).step_by(nr).enumerate() {
        let c1 = (c0 + nr).min(j1);
        let dst = &mut out[q * kk * nr..][..kk * nr];
        segments(g, c0, c1, segs);
        let lanes = c1 - c0;
        for ci in 0..g.c_in {
            for ky in 0..g.kh {
                for kx in 0..g.kw {
                    let r = (ci * g.kh + ky) * g.kw + kx;
                    let d = &mut dst[r * nr..][..nr];
                    for s in segs.iter() {
                        gather_row(g, x, s, ci, ky, kx, vox[kx], &mut d[s.col - c0..], 1);
                    }
                    d[lanes..].fill(0.0);
                }
            }
        }
    }
}

/// B panels (`nr` column-matrix rows wide, one step per pixel) of rows `k0..k1` over columns
/// `j0..j1`: the transposed column matrix, the backward-weight GEMM's B operand. Each panel's
/// rows are gathered by contiguous copies into `rows`, then transposed in registers.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pack_cols_t(
    g: &Conv2dGeom,
    mk: &Micro,
    x: &[f32],
    (k0, k1): (usize, usize),
    (j0, j1): (usize, usize),
    segs: &mut Vec<Seg>,
    rows: &mut Vec<f32>,
    out: &mut [f32],
) {
    let (nr, kc) = (mk.nr, j1 - j0);
    let vox = valid_ox_all(g);
    segments(g, j0, j1, segs);
    rows.resize(nr * kc, 0.0);
    for (q, r0) in (k0..k1).step_by(nr).enumerate() {
        let r1 = (r0 + nr).min(k1);
        let dst = &mut out[q * kc * nr..][..kc * nr];
        for r in r0..r1 {
            let (ci, ky, kx) = (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw);
            let d = &mut rows[(r - r0) * kc..][..kc];
            for s in segs.iter() {
                gather_row(g, x, s, ci, ky, kx, vox[kx], &mut d[s.col - j0..], 1);
            }
        }
        // SAFETY: `rows` holds (r1 - r0) rows of kc floats (stride kc); dst holds kc * nr.
        unsafe { mk.pack_t(rows.as_ptr(), kc, r1 - r0, kc, dst.as_mut_ptr(), nr) };
    }
}

/// Panels of `mr` lanes over channels `c0..c1` of a `[n, c, P]` buffer `v` (dy), one step per
/// column `j0..j1`: the backward-weight GEMM's A operand (lane = channel), transposed in
/// registers straight from `v`'s rows.
pub(crate) fn pack_channels_t(
    mk: &Micro,
    c: usize,
    p: usize,
    v: &[f32],
    (c0, c1): (usize, usize),
    (j0, j1): (usize, usize),
    out: &mut [f32],
) {
    let (w, kc) = (mk.mr, j1 - j0);
    for (q, r0) in (c0..c1).step_by(w).enumerate() {
        let r1 = (r0 + w).min(c1);
        let dst = &mut out[q * kc * w..][..kc * w];
        for (img, q0, len, col) in image_runs(p, j0, j1) {
            let src = &v[(img * c + r0) * p + q0..][..(r1 - r0 - 1) * p + len];
            let d = &mut dst[(col - j0) * w..][..len * w];
            // SAFETY: src covers rows r0..r1 of image `img` (stride p), len pixels each;
            // d holds len steps of w lanes.
            unsafe { mk.pack_t(src.as_ptr(), p, r1 - r0, len, d.as_mut_ptr(), w) };
        }
    }
}

/// B panels (`nr` columns wide, one step per channel) of columns `j0..j1` of a `[n, c, P]`
/// buffer (dy): the backward-data GEMM's B operand. Each step is a contiguous copy.
pub(crate) fn pack_channels(
    nr: usize,
    c: usize,
    p: usize,
    v: &[f32],
    (j0, j1): (usize, usize),
    out: &mut [f32],
) {
    for (q, c0) in (j0..j1).step_by(nr).enumerate() {
        let c1 = (c0 + nr).min(j1);
        let dst = &mut out[q * c * nr..][..c * nr];
        for (img, q0, len, col) in image_runs(p, c0, c1) {
            for ch in 0..c {
                dst[ch * nr + col - c0..][..len]
                    .copy_from_slice(&v[(img * c + ch) * p + q0..][..len]);
            }
        }
        for ch in 0..c {
            dst[ch * nr + (c1 - c0)..(ch + 1) * nr].fill(0.0);
        }
    }
}

/// Adds the column-matrix block `col` (`kk` rows of `j1 - j0` columns, row-major) into `dx`,
/// every tap's value to the input pixel it read. `dx_img0` is the image that `dx` starts with
/// (the caller hands over only the images these columns belong to).
pub(crate) fn col2im_add(
    g: &Conv2dGeom,
    col: &[f32],
    (j0, j1): (usize, usize),
    segs: &mut Vec<Seg>,
    dx: &mut [f32],
    dx_img0: usize,
) {
    let ncols = j1 - j0;
    let vox = valid_ox_all(g);
    segments(g, j0, j1, segs);
    for ci in 0..g.c_in {
        for ky in 0..g.kh {
            for kx in 0..g.kw {
                let r = (ci * g.kh + ky) * g.kw + kx;
                let (lo, hi) = vox[kx];
                let src_row = &col[r * ncols..][..ncols];
                for s in segs.iter() {
                    let Some(iy) = input_row(g, s.oy, ky) else {
                        continue;
                    };
                    let (a, b) = (s.ox0, s.ox0 + s.len);
                    let (vlo, vhi) = (lo.clamp(a, b), hi.clamp(a, b));
                    if vlo >= vhi {
                        continue;
                    }
                    let plane = ((s.img - dx_img0) * g.c_in + ci) * g.h + iy;
                    let dst = &mut dx[plane * g.w..][..g.w];
                    let src = &src_row[s.col - j0 + (vlo - a)..][..vhi - vlo];
                    let ix0 = vlo * g.sw + kx - g.pw;
                    if g.sw == 1 {
                        for (d, v) in dst[ix0..ix0 + src.len()].iter_mut().zip(src) {
                            *d += *v;
                        }
                    } else {
                        for (d, v) in dst[ix0..].iter_mut().step_by(g.sw).zip(src) {
                            *d += *v;
                        }
                    }
                }
            }
        }
    }
}
