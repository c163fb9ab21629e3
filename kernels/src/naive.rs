//! Reference twins of every fast kernel: plain loops, sums in f64, no tiling, no threads.
//! Same signatures and semantics as the fast kernels; the tests use them as the oracle.

use crate::gemm::{Gemm, MatMut, MatRef};
use crate::geom::{Conv2dGeom, Pool2dGeom, NO_ARGMAX};

/// `C = alpha * A * B + beta * C` by the triple loop (f64 sums). Same contract as
/// [`Gemm::run`], including that `beta == 0` ignores `C`'s old contents.
pub fn sgemm(g: &Gemm, c: MatMut) {
    let at = |s: &MatRef, i: usize, j: usize| -> f32 {
        s.data[(i as isize * s.rs + j as isize * s.cs) as usize]
    };
    for i in 0..g.m {
        for j in 0..g.n {
            let mut sum = 0.0f64;
            for l in 0..g.k {
                sum += at(&g.a, i, l) as f64 * at(&g.b, l, j) as f64;
            }
            let ci = (i as isize * c.rs + j as isize * c.cs) as usize;
            let old = if g.beta == 0.0 {
                0.0
            } else {
                g.beta as f64 * c.data[ci] as f64
            };
            c.data[ci] = (g.alpha as f64 * sum + old) as f32;
        }
    }
}

/// Input coordinate of output coordinate `o` under kernel tap `k`, if inside `0..len`.
fn tap(o: usize, k: usize, s: usize, p: usize, len: usize) -> Option<usize> {
    let i = (o * s + k) as isize - p as isize;
    (i >= 0 && (i as usize) < len).then_some(i as usize)
}

/// Visits every product of a convolution as `f(x index, w index, y index)`, in the order b,
/// co, oy, ox, ci, ky, kx (taps in the padding skipped): the one loop nest of the three
/// reference passes. Each output's f64 sum then runs over its products in that order.
fn for_each_product(g: &Conv2dGeom, mut f: impl FnMut(usize, usize, usize)) {
    let (oh, ow) = (g.out_h(), g.out_w());
    for b in 0..g.n {
        for co in 0..g.c_out {
            for oy in 0..oh {
                for ox in 0..ow {
                    let yi = ((b * g.c_out + co) * oh + oy) * ow + ox;
                    for ci in 0..g.c_in {
                        for ky in 0..g.kh {
                            let Some(iy) = tap(oy, ky, g.sh, g.ph, g.h) else {
                                continue;
                            };
                            for kx in 0..g.kw {
                                let Some(ix) = tap(ox, kx, g.sw, g.pw, g.w) else {
                                    continue;
                                };
                                let xi = ((b * g.c_in + ci) * g.h + iy) * g.w + ix;
                                f(xi, ((co * g.c_in + ci) * g.kh + ky) * g.kw + kx, yi);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Rounds the f64 sums into `out`.
fn store(out: &mut [f32], acc: Vec<f64>) {
    for (o, a) in out.iter_mut().zip(acc) {
        *o = a as f32;
    }
}

/// Direct convolution: `y[b,co,oy,ox] = Σ x[b,ci,oy*sh+ky-ph,ox*sw+kx-pw] * w[co,ci,ky,kx]`.
pub fn conv2d_forward(g: &Conv2dGeom, x: &[f32], w: &[f32], y: &mut [f32]) {
    g.check_lens(x.len(), w.len(), y.len(), ["x", "w", "y"]);
    let mut acc = vec![0.0f64; y.len()];
    for_each_product(g, |xi, wi, yi| acc[yi] += x[xi] as f64 * w[wi] as f64);
    store(y, acc);
}

/// Scatter form of the adjoint: every product of the forward pass sends `dy * w` back to
/// the input pixel it read.
pub fn conv2d_backward_data(g: &Conv2dGeom, dy: &[f32], w: &[f32], dx: &mut [f32]) {
    g.check_lens(dx.len(), w.len(), dy.len(), ["dx", "w", "dy"]);
    let mut acc = vec![0.0f64; dx.len()];
    for_each_product(g, |xi, wi, yi| acc[xi] += dy[yi] as f64 * w[wi] as f64);
    store(dx, acc);
}

/// `dw[co,ci,ky,kx] = Σ_{b,oy,ox} dy[b,co,oy,ox] * x[b,ci,oy*sh+ky-ph,ox*sw+kx-pw]`, each sum
/// in the order b, oy, ox.
pub fn conv2d_backward_weight(g: &Conv2dGeom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    g.check_lens(x.len(), dw.len(), dy.len(), ["x", "dw", "dy"]);
    let mut acc = vec![0.0f64; dw.len()];
    for_each_product(g, |xi, wi, yi| acc[wi] += dy[yi] as f64 * x[xi] as f64);
    store(dw, acc);
}

/// Max pooling by the PyTorch CPU rule, scanning every window position (padding included,
/// as `-inf`) row-major. The index starts at the window's first in-image pixel; a value
/// replaces the running max if strictly greater or NaN (so the last NaN in a window wins).
pub fn maxpool2d_forward(g: &Pool2dGeom, x: &[f32], y: &mut [f32], argmax: &mut [u32]) {
    g.check_lens(x.len(), y.len(), ["x", "y"]);
    assert_eq!(argmax.len(), y.len(), "maxpool2d: argmax must match y");
    let (oh, ow) = (g.out_h(), g.out_w());
    let plane = g.h * g.w;
    for pl in 0..g.n * g.c {
        let xs = &x[pl * plane..][..plane];
        for oy in 0..oh {
            for ox in 0..ow {
                let mut best = f32::NEG_INFINITY;
                let mut idx = None;
                let mut first_valid = None;
                for ky in 0..g.k {
                    for kx in 0..g.k {
                        let iy = (oy * g.s + ky) as isize - g.p as isize;
                        let ix = (ox * g.s + kx) as isize - g.p as isize;
                        let inside =
                            iy >= 0 && ix >= 0 && (iy as usize) < g.h && (ix as usize) < g.w;
                        let v = if inside {
                            xs[iy as usize * g.w + ix as usize]
                        } else {
                            f32::NEG_INFINITY
                        };
                        let at = inside.then(|| (iy as usize * g.w + ix as usize) as u32);
                        if first_valid.is_none() {
                            first_valid = at;
                        }
                        if v > best || v.is_nan() {
                            best = v;
                            idx = at;
                        }
                    }
                }
                let o = pl * oh * ow + oy * ow + ox;
                y[o] = best;
                argmax[o] = idx.or(first_valid).unwrap_or(NO_ARGMAX);
            }
        }
    }
}

/// Routes each output gradient to its recorded winner (adding, in output order).
pub fn maxpool2d_backward(g: &Pool2dGeom, dy: &[f32], argmax: &[u32], dx: &mut [f32]) {
    g.check_lens(dx.len(), dy.len(), ["dx", "dy"]);
    assert_eq!(argmax.len(), dy.len(), "maxpool2d: argmax must match dy");
    let (oh, ow) = (g.out_h(), g.out_w());
    let plane = g.h * g.w;
    let mut acc = vec![0.0f64; dx.len()];
    for pl in 0..g.n * g.c {
        for o in 0..oh * ow {
            let a = argmax[pl * oh * ow + o];
            if a != NO_ARGMAX {
                acc[pl * plane + a as usize] += dy[pl * oh * ow + o] as f64;
            }
        }
    }
    for (o, a) in dx.iter_mut().zip(acc) {
        *o = a as f32;
    }
}

/// `y[b,c] = mean of x[b,c,:]`.
pub fn global_avgpool_forward(n: usize, c: usize, hw: usize, x: &[f32], y: &mut [f32]) {
    assert_eq!(x.len(), n * c * hw, "global_avgpool: x has wrong length");
    assert_eq!(y.len(), n * c, "global_avgpool: y has wrong length");
    assert!(hw > 0 || y.is_empty(), "global_avgpool: empty planes");
    for (i, yv) in y.iter_mut().enumerate() {
        let s: f64 = x[i * hw..][..hw].iter().map(|&v| v as f64).sum();
        *yv = (s / hw as f64) as f32;
    }
}

/// `dx[b,c,i] = dy[b,c] / hw`.
pub fn global_avgpool_backward(n: usize, c: usize, hw: usize, dy: &[f32], dx: &mut [f32]) {
    assert_eq!(dy.len(), n * c, "global_avgpool: dy has wrong length");
    assert_eq!(dx.len(), n * c * hw, "global_avgpool: dx has wrong length");
    for (i, &d) in dy.iter().enumerate() {
        for v in &mut dx[i * hw..][..hw] {
            *v = (d as f64 / hw as f64) as f32;
        }
    }
}
