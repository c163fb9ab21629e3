//! Backward-data of a stride-1 convolution as a forward convolution, for the bf16 pair
//! kernels: `dx[ci, iy, ix] = Σ dy[co, iy + ph - ky, ix + pw - kx] · w[co, ci, ky, kx]` is the
//! correlation of `dy`, padded by `kh - 1 - ph` (`kw - 1 - pw`), with the flipped, transposed
//! kernel `w'[ci, co, ky, kx] = w[co, ci, kh - 1 - ky, kw - 1 - kx]`. So the forward's packing
//! straight into bf16 pairs serves it, and no column matrix is added back into `dx` (col2im):
//! every element of `dx` is one sum over K = (co, ky, kx) in that order.

use super::pack_pairs::{panels_of_words, round_row, simd_for};
use crate::geom::Conv2dGeom;
use crate::micro::Micro;
use rayon::prelude::*;

/// Whether the route above applies and pays: stride 1, padding below the kernel size, and
/// at least 1 pixel of `dx` per input channel. Below that the flipped weights' packing costs
/// more than col2im saves (2.4 M weights on layer 4: at 64×85, 192 pixels per 512 channels,
/// 3.1 ms against the column route's 2.1; at batch 1, 256×341, 88 pixels, 2.4 against 1.4),
/// while with more pixels it gained up to 1.9× (layer 1 at batch 1, 256×341: 0.80 ms against
/// 1.55; 1.0–1.5× at batch 32), and on layer 4 at 128×171 (768 pixels per 512 channels) it
/// took 6.1 ms against f32 Winograd's 8.6.
pub(crate) fn applies(g: &Conv2dGeom) -> bool {
    g.sh == 1 && g.sw == 1 && g.ph < g.kh && g.pw < g.kw && g.n * g.h * g.w >= g.c_in
}

/// The forward's packed A (pair kernel `mk`) of the flipped, transposed kernel `w'` of `g`:
/// rows ci of `c_in`, K = (co, ky, kx) of `c_out · kh · kw`.
pub(crate) fn flipped_weight_pairs(mk: &Micro, g: &Conv2dGeom, w: &[f32]) -> Vec<f32> {
    // w' (rows ci, K = (co, ky, kx)) straight as pair words: w rounded to bf16 once, then
    // each row gathered from it (flipping both kernel axes reverses a kernel's taps) and
    // joined into words, then moved into panels. (Writing w' in f32 and packing it as the
    // forward does cost more than the bf16 GEMM on layer 4's 2×3 plane.)
    let khw = g.kh * g.kw;
    let kk = g.c_out * khw;
    let simd = simd_for(mk);
    let mut wb = vec![0u16; w.len()];
    wb.par_chunks_mut(4096)
        .zip(w.par_chunks(4096))
        .for_each(|(d, s)| round_row(s, d, simd));
    let kp = kk.div_ceil(2);
    let mut words = vec![0u32; g.c_in * kp];
    if kp > 0 {
        words.par_chunks_mut(kp).enumerate().for_each_init(
            Vec::new,
            |row: &mut Vec<u16>, (ci, d)| {
                row.clear();
                for co in 0..g.c_out {
                    row.extend(wb[(co * g.c_in + ci) * khw..][..khw].iter().rev());
                }
                // The A pad past an odd K is +0.
                row.push(0);
                for (p, dp) in d.iter_mut().enumerate() {
                    *dp = (row[2 * p] as u32) << 16 | row[2 * p + 1] as u32;
                }
            },
        );
    }
    panels_of_words(mk, g.c_in, kk, &words)
}

/// The forward geometry of `g`'s backward-data.
pub(crate) fn transposed(g: &Conv2dGeom) -> Conv2dGeom {
    Conv2dGeom {
        n: g.n,
        c_in: g.c_out,
        h: g.out_h(),
        w: g.out_w(),
        c_out: g.c_in,
        kh: g.kh,
        kw: g.kw,
        sh: 1,
        sw: 1,
        ph: g.kh - 1 - g.ph,
        pw: g.kw - 1 - g.pw,
    }
}
