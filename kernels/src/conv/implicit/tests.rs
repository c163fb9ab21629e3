//! The implicit GEMM against a reference sum written from the geometry alone, on both routes
//! and both paths, to the bit.

use super::*;
use crate::bf16::{dp_pair, f32_to_bf16, micro_on, Bf16Path};
use crate::testdata::{fill, pixel_tile_rows};

/// The K steps `(pair, tap)` of output pixel `(oy, ox)` on route `r`, in order: by
/// columns pair then tap; by pixels kernel row, pair, kernel column, from the first to the
/// last kernel row that reads the input for some output row of the pixel's tile
/// ([`pixel_tile_rows`]).
fn steps(g: &Conv2dGeom, r: Route, oy: usize, ox: usize) -> Vec<(usize, usize)> {
    let (cp, kh, kw) = (g.c_in.div_ceil(2), g.kh, g.kw);
    if r == Route::Columns {
        return (0..cp)
            .flat_map(|c| (0..kh * kw).map(move |t| (c, t)))
            .collect();
    }
    let rows = pixel_tile_rows(g, oy, ox);
    let reads = |ky: usize| {
        rows.iter().any(|&y| {
            let iy = (y * g.sh + ky) as isize - g.ph as isize;
            iy >= 0 && iy < g.h as isize
        })
    };
    // From the first kernel row one of the rows reads to the last (a kernel row between that
    // none reads, where the input is shorter than the stride, still runs).
    let first = (0..kh)
        .find(|&ky| reads(ky))
        .expect("an output row reads the input");
    let last = (0..kh).rev().find(|&ky| reads(ky)).unwrap();
    (first..=last)
        .flat_map(|ky| (0..cp).flat_map(move |c| (0..kw).map(move |kx| (c, ky * kw + kx))))
        .collect()
}

/// The sum the module docs define, element by element from the geometry alone.
fn reference(g: &Conv2dGeom, r: Route, x: &[f32], w: &[f32], scale: Option<&[f32]>) -> Vec<f32> {
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut y = vec![0f32; g.y_len()];
    let xv = |n: usize, c: usize, iy: isize, ix: isize| -> u16 {
        if c >= g.c_in {
            return PAD_LO as u16;
        }
        if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
            return 0;
        }
        f32_to_bf16(x[((n * g.c_in + c) * g.h + iy as usize) * g.w + ix as usize])
    };
    let wv = |co: usize, c: usize, t: usize| -> u16 {
        if c >= g.c_in {
            return 0;
        }
        let s = scale.map_or(1.0, |s| s[co]);
        f32_to_bf16(w[(co * g.c_in + c) * g.kh * g.kw + t] * s)
    };
    for n in 0..g.n {
        for co in 0..g.c_out {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = 0f32;
                    for (c, t) in steps(g, r, oy, ox) {
                        let (ky, kx) = (t / g.kw, t % g.kw);
                        let iy = (oy * g.sh + ky) as isize - g.ph as isize;
                        let ix = (ox * g.sw + kx) as isize - g.pw as isize;
                        let a = (wv(co, 2 * c, t) as u32) << 16 | wv(co, 2 * c + 1, t) as u32;
                        let b =
                            (xv(n, 2 * c, iy, ix) as u32) << 16 | xv(n, 2 * c + 1, iy, ix) as u32;
                        acc = dp_pair(acc, a, b);
                    }
                    y[((n * g.c_out + co) * oh + oy) * ow + ox] = acc;
                }
            }
        }
    }
    y
}

fn geom(
    n: usize,
    c_in: usize,
    (h, w): (usize, usize),
    c_out: usize,
    (kh, kw): (usize, usize),
    (ph, pw): (usize, usize),
) -> Conv2dGeom {
    Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh,
        kw,
        sh: 1,
        sw: 1,
        ph,
        pw,
    }
}

fn strided(g: Conv2dGeom, sh: usize, sw: usize) -> Conv2dGeom {
    Conv2dGeom { sh, sw, ..g }
}

const ROUTES: [Route; 2] = [Route::Columns, Route::Pixels];

fn paths() -> Vec<&'static Micro> {
    [Bf16Path::Portable, Bf16Path::Avx512Bf16]
        .into_iter()
        .filter(|p| p.supported())
        .map(micro_on)
        .collect()
}

/// Every path equals the reference to the bit: odd and even channels, rows off the
/// panel height, planes narrower than a vector and wider than a tile, unequal paddings,
/// 3×3, 5×3 and 2×2 kernels, with and without a (partly negative) scale, with special
/// values (NaN, ±0, denormals, ties) in the input.
#[test]
fn forward_matches_the_reference_on_every_path() {
    let cases = [
        geom(2, 5, (7, 9), 11, (3, 3), (1, 1)),
        geom(1, 4, (3, 2), 8, (3, 3), (1, 1)),
        geom(3, 6, (5, 37), 9, (3, 3), (1, 1)),
        geom(1, 3, (6, 6), 5, (5, 3), (2, 0)),
        geom(2, 2, (4, 5), 3, (2, 2), (0, 1)),
        // Phases: 3×3/2 (odd and even sizes), a 7×7/2 stem, 1×1/2, 3×3 at strides 3 and
        // (2, 1), a 2×2/3 kernel smaller than its stride.
        strided(geom(2, 5, (9, 37), 7, (3, 3), (1, 1)), 2, 2),
        strided(geom(1, 4, (8, 6), 9, (3, 3), (1, 1)), 2, 2),
        strided(geom(1, 3, (13, 19), 4, (7, 7), (3, 3)), 2, 2),
        strided(geom(2, 6, (7, 40), 5, (1, 1), (0, 0)), 2, 2),
        strided(geom(1, 3, (10, 11), 3, (3, 3), (1, 1)), 3, 3),
        strided(geom(1, 4, (6, 9), 3, (3, 3), (1, 1)), 2, 1),
        strided(geom(2, 5, (11, 10), 9, (2, 2), (1, 1)), 3, 3),
        // By pixels within rows: layer 4's 4×6 plane (odd channels), a strided layer's.
        geom(2, 7, (4, 6), 9, (3, 3), (1, 1)),
        strided(geom(1, 4, (8, 12), 5, (3, 3), (1, 1)), 2, 2),
        // An input shorter than the stride: a tile's two rows read kernel rows 2 and 0 only.
        strided(geom(1, 4, (1, 5), 3, (3, 3), (2, 1)), 2, 2),
    ];
    for g in cases {
        let mut x = fill(g.x_len(), 1);
        let mut w = fill(g.w_len(), 2);
        // A NaN weight at the first tap: by columns the border outputs multiply it by the
        // padding (NaN); by pixels the tiles of the top row skip that kernel row.
        w[0] = f32::NAN;
        let specials = [
            f32::NAN,
            -0.0,
            1e-40,
            -1e-40,
            1.0 + f32::EPSILON * 64.0,
            f32::INFINITY,
        ];
        let len = x.len();
        for (i, &v) in specials.iter().enumerate() {
            x[(i * 7919) % len] = v;
        }
        let scale: Vec<f32> = (0..g.c_out)
            .map(|i| if i % 3 == 0 { -0.7 } else { 1.3 })
            .collect();
        for sc in [None, Some(&scale[..])] {
            for (mk, r) in paths().into_iter().flat_map(|m| ROUTES.map(|r| (m, r))) {
                let want = reference(&g, r, &x, &w, sc);
                let pa = pack_weights_on(r, mk, &g, &w, sc);
                let mut y = vec![1f32; g.y_len()];
                forward_on(r, mk, &g, &pa, &x, &mut y);
                let same = y.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits());
                assert!(
                    same,
                    "{g:?} on {:?} by {r:?}, scale {}",
                    mk.isa,
                    sc.is_some()
                );
            }
        }
    }
}

/// The flipped packing computes the backward-data: against the reference run on the
/// transposed geometry with the flipped kernel written out.
#[test]
fn flipped_weights_give_the_transposed_forward() {
    let g = Conv2dGeom {
        n: 2,
        c_in: 5,
        h: 6,
        w: 7,
        c_out: 3,
        kh: 3,
        kw: 3,
        sh: 1,
        sw: 1,
        ph: 1,
        pw: 1,
    };
    let gt = super::super::transposed::transposed(&g);
    let w = fill(g.w_len(), 3);
    let dy = fill(g.y_len(), 4);
    let mut wt = vec![0f32; gt.w_len()];
    for co in 0..g.c_out {
        for ci in 0..g.c_in {
            for t in 0..9 {
                wt[(ci * g.c_out + co) * 9 + t] = w[(co * g.c_in + ci) * 9 + 8 - t];
            }
        }
    }
    for (mk, r) in paths().into_iter().flat_map(|m| ROUTES.map(|r| (m, r))) {
        let want = reference(&gt, r, &dy, &wt, None);
        let mut dx = vec![0f32; gt.y_len()];
        forward_on(r, mk, &gt, &pack_flipped_on(r, mk, &g, &w), &dy, &mut dx);
        assert!(dx
            .iter()
            .zip(&want)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}
