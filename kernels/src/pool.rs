//! Max pooling with argmax (PyTorch CPU tie rule) and global average pooling, parallel
//! over `(image, channel)` planes.

use crate::{Pool2dGeom, NO_ARGMAX};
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
    y.par_chunks_mut(oh * ow)
        .zip(argmax.par_chunks_mut(oh * ow))
        .enumerate()
        .for_each(|(pl, (ys, am))| {
            let xs = &x[pl * plane..][..plane];
            for oy in 0..oh {
                let (iy0, iy1) = window(oy, g.k, g.s, g.p, g.h);
                for ox in 0..ow {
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
