//! Packing between NCHW images and the microkernel's panels, with no column matrix in between
//! (implicit im2col), and the scatter-add back (col2im) for backward-data.
//!
//! Column space: the output pixels of all images in order, `j = img * P + oy * out_w + ox`
//! (`P = out_h * out_w`), so one GEMM may span several small images. Row space of the column
//! matrix: `r = (ci * kh + ky) * kw + kx`, the weight's inner order. A range of columns is
//! walked as [`Seg`]ments, runs of pixels of one image row.

use crate::geom::Conv2dGeom;
use crate::micro::Micro;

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

/// `valid_ox` for every `kx`.
pub(crate) fn valid_ox_all(g: &Conv2dGeom) -> Vec<(usize, usize)> {
    (0..g.kw).map(|kx| valid_ox(g, kx)).collect()
}

/// `(ci, ky, kx)` of column-matrix row `r`.
#[inline]
fn taps(g: &Conv2dGeom, r: usize) -> (usize, usize, usize) {
    (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw)
}

/// Steps `(ci, ky, kx)` to the next column-matrix row.
#[inline]
fn next_tap(g: &Conv2dGeom, t: &mut (usize, usize, usize)) {
    t.2 += 1;
    if t.2 == g.kw {
        t.2 = 0;
        t.1 += 1;
        if t.1 == g.kh {
            t.1 = 0;
            t.0 += 1;
        }
    }
}

/// Columns `t` of segment `s` whose tap `kx` reads inside the image, as `tlo..thi`.
#[inline]
fn seg_valid(s: &Seg, (lo, hi): (usize, usize)) -> (usize, usize) {
    let (a, b) = (s.ox0, s.ox0 + s.len);
    (lo.clamp(a, b) - a, hi.clamp(a, b) - a)
}

/// `n` floats from `src` to `dst` without a call into the C library: the runs here are
/// mostly a few pixels long (one output row of a small plane), where `memcpy`'s dispatch
/// costs more than the copy.
#[inline(always)]
pub(crate) unsafe fn copy_short(src: *const f32, dst: *mut f32, n: usize) {
    if n > 64 {
        return std::ptr::copy_nonoverlapping(src, dst, n);
    }
    let mut t = 0;
    while t + 8 <= n {
        (dst.add(t) as *mut [f32; 8])
            .write_unaligned((src.add(t) as *const [f32; 8]).read_unaligned());
        t += 8;
    }
    if t + 4 <= n {
        (dst.add(t) as *mut [f32; 4])
            .write_unaligned((src.add(t) as *const [f32; 4]).read_unaligned());
        t += 4;
    }
    while t < n {
        *dst.add(t) = *src.add(t);
        t += 1;
    }
}

/// `dst[t] = src[2t]` for `t < 8 · groups`, 8 at a time by register deinterleaves.
///
/// # Safety
/// AVX2 must be present; `src` readable for `16 · groups` floats, `dst` writable for
/// `8 · groups`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn evens_avx2(src: *const f32, dst: *mut f32, groups: usize) {
    use core::arch::x86_64::*;
    for gi in 0..groups {
        let a = _mm256_loadu_ps(src.add(16 * gi));
        let b = _mm256_loadu_ps(src.add(16 * gi + 8));
        // [a0 a2 b0 b2 | a4 a6 b4 b6], then the 64-bit pairs reordered to a0 a2 a4 a6 b0 ..
        let e = _mm256_shuffle_ps::<0x88>(a, b);
        let e = _mm256_castpd_ps(_mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(e)));
        _mm256_storeu_ps(dst.add(8 * gi), e);
    }
}

/// `n` zeros at `dst`, likewise without a call for short runs.
#[inline(always)]
unsafe fn zero_short(dst: *mut f32, n: usize) {
    if n > 64 {
        return std::ptr::write_bytes(dst, 0, n);
    }
    let mut t = 0;
    while t + 8 <= n {
        (dst.add(t) as *mut [f32; 8]).write_unaligned([0.0; 8]);
        t += 8;
    }
    while t < n {
        *dst.add(t) = 0.0;
        t += 1;
    }
}

/// Writes rows `r0..r1` of the column matrix over the columns of `segs` (the first at `j0`):
/// element `(r, j)` goes to `out[(r - r0) * rstride + j - j0]`; taps that read padding give 0.
/// Row by row, so each row of `out` is written front to back.
///
/// # Safety
/// `out` must be writable at every such offset, and `segs` must describe columns of `g`'s
/// output (so every tap read is inside `x`, which must hold `g.x_len()` floats).
unsafe fn im2col_block(
    g: &Conv2dGeom,
    x: &[f32],
    (r0, r1): (usize, usize),
    segs: &[Seg],
    j0: usize,
    out: *mut f32,
    rstride: usize,
) {
    debug_assert_eq!(x.len(), g.x_len());
    let vox = valid_ox_all(g);
    let x_end = x.as_ptr().add(x.len());
    let simd = crate::micro::simd_ok();
    let mut tap = taps(g, r0);
    for r in r0..r1 {
        let (ci, ky, kx) = tap;
        next_tap(g, &mut tap);
        let row = out.add((r - r0) * rstride);
        let (vlo, vhi) = vox[kx];
        for s in segs {
            let d = row.add(s.col - j0);
            let iy = (s.oy * g.sh + ky) as isize - g.ph as isize;
            // Columns t of the segment whose tap reads inside the image row.
            let tlo = vlo.clamp(s.ox0, s.ox0 + s.len) - s.ox0;
            let thi = vhi.clamp(s.ox0, s.ox0 + s.len) - s.ox0;
            if iy < 0 || iy as usize >= g.h || tlo >= thi {
                zero_short(d, s.len);
                continue;
            }
            zero_short(d, tlo);
            zero_short(d.add(thi), s.len - thi);
            // Input column of t = tlo; in range by `valid_ox`.
            let ix0 = (s.ox0 + tlo) * g.sw + kx - g.pw;
            let src = x
                .as_ptr()
                .add(((s.img * g.c_in + ci) * g.h + iy as usize) * g.w + ix0);
            let n = thi - tlo;
            if g.sw == 1 {
                copy_short(src, d.add(tlo), n);
            } else {
                // Stride 2 (stem, downsampling layers): whole groups of 8 by register
                // deinterleaves where the 16-float reads stay inside x.
                let mut t = 0;
                #[cfg(target_arch = "x86_64")]
                if g.sw == 2 && simd {
                    let avail = x_end.offset_from(src).max(0) as usize;
                    let groups = n.min(avail / 2) / 8;
                    let groups = if 16 * groups <= avail {
                        groups
                    } else {
                        groups.saturating_sub(1)
                    };
                    if groups > 0 {
                        evens_avx2(src, d.add(tlo), groups);
                        t = 8 * groups;
                    }
                }
                while t < n {
                    *d.add(tlo + t) = *src.add(t * g.sw);
                    t += 1;
                }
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
    assert_eq!(x.len(), g.x_len(), "pack_cols: x");
    let kk = g.c_in * g.kh * g.kw;
    for (q, c0) in (j0..j1).step_by(nr).enumerate() {
        let c1 = (c0 + nr).min(j1);
        let dst = &mut out[q * kk * nr..][..kk * nr];
        segments(g, c0, c1, segs);
        // SAFETY: rows 0..kk at stride nr, columns 0..c1-c0 <= nr: inside `dst`; the
        // segments are columns of g's output.
        unsafe { im2col_block(g, x, (0, kk), segs, c0, dst.as_mut_ptr(), nr) };
        if c1 - c0 < nr {
            for r in 0..kk {
                dst[r * nr + (c1 - c0)..(r + 1) * nr].fill(0.0);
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
    assert_eq!(x.len(), g.x_len(), "pack_cols_t: x");
    let (nr, kc) = (mk.nr, j1 - j0);
    segments(g, j0, j1, segs);
    rows.resize(nr * kc, 0.0);
    for (q, r0) in (k0..k1).step_by(nr).enumerate() {
        let r1 = (r0 + nr).min(k1);
        let dst = &mut out[q * kc * nr..][..kc * nr];
        // SAFETY: rows r0..r1 (<= nr of them) at stride kc, columns 0..kc: inside `rows`.
        unsafe { im2col_block(g, x, (r0, r1), segs, j0, rows.as_mut_ptr(), kc) };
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
    let kk = g.c_in * g.kh * g.kw;
    assert!(col.len() >= kk * ncols, "col2im: column block too short");
    segments(g, j0, j1, segs);
    let x_plane = g.c_in * g.h * g.w;
    if let (Some(first), Some(last)) = (segs.first(), segs.last()) {
        assert!(
            first.img >= dx_img0 && (last.img + 1 - dx_img0) * x_plane <= dx.len(),
            "col2im: dx does not hold the images of these columns"
        );
    }
    // SAFETY: lengths checked above; `dx` is borrowed mutably.
    unsafe { col2im_add_raw(g, col, (0, g.c_in), segs, dx.as_mut_ptr(), dx_img0) }
}

/// [`col2im_add`] for the input channels `c0..c1` only: `col` holds their rows of the column
/// matrix (`(c1 - c0) * kh * kw` rows) over the columns of `segs`, which must already hold
/// `segments(g, j0, j1)`. Each dx element receives its terms in the same order as from a call
/// over all channels.
///
/// # Safety
/// `col` must hold that many rows of `segs`' column count; `dx` must be valid for reads and
/// writes of channels `c0..c1` of every image the segments name (counted from `dx_img0`), and
/// no one else may touch those planes during the call.
pub(crate) unsafe fn col2im_add_raw(
    g: &Conv2dGeom,
    col: &[f32],
    (c0, c1): (usize, usize),
    segs: &[Seg],
    dx: *mut f32,
    dx_img0: usize,
) {
    let (Some(first), Some(last)) = (segs.first(), segs.last()) else {
        return;
    };
    let (j0, ncols) = (first.col, last.col + last.len - first.col);
    let khw = g.kh * g.kw;
    let (r0, r1) = (c0 * khw, c1 * khw);
    assert!(
        col.len() >= (r1 - r0) * ncols,
        "col2im: column block too short"
    );
    let vox = valid_ox_all(g);
    for s in segs.iter() {
        let mut tap = (c0, 0, 0);
        for r in r0..r1 {
            let (ci, ky, kx) = tap;
            next_tap(g, &mut tap);
            let iy = (s.oy * g.sh + ky) as isize - g.ph as isize;
            if iy < 0 || iy as usize >= g.h {
                continue;
            }
            let (tlo, thi) = seg_valid(s, vox[kx]);
            if tlo >= thi {
                continue;
            }
            let ix0 = (s.ox0 + tlo) * g.sw + kx - g.pw;
            let n = thi - tlo;
            // SAFETY: the source run is columns s.col - j0 + tlo.. of row r - r0 of `col`
            // (checked length); the destination is input row iy, columns ix0 + t * sw with
            // t < n, which valid_ox keeps inside the row, of plane (s.img, ci): valid and
            // ours by the caller's contract.
            unsafe {
                let src = col.as_ptr().add((r - r0) * ncols + s.col - j0 + tlo);
                let dst =
                    dx.add((((s.img - dx_img0) * g.c_in + ci) * g.h + iy as usize) * g.w + ix0);
                if g.sw == 1 {
                    for t in 0..n {
                        *dst.add(t) += *src.add(t);
                    }
                } else {
                    for t in 0..n {
                        *dst.add(t * g.sw) += *src.add(t);
                    }
                }
            }
        }
    }
}
