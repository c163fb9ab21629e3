//! The bf16 backward-weight of a stride-1 convolution as an implicit GEMM: no im2col panel.
//!
//! `dW[co][ci][tap] = Σ_pixels dy[co][q] · x[ci][q + offset(tap)]`: K runs over output pixels,
//! so the pairs the bf16 kernel multiplies are two neighbouring pixels of one channel, not two
//! channels of one pixel as in the forward ([`super::implicit`]). The tile is the forward's
//! by-pixels one ([`crate::bf16::PixelsFn`]) turned to this use: [`PIX_MR`] input channels
//! down, each one's word broadcast, and 64 output channels across the lanes.
//!
//! - The input of each image is rounded once into the forward's padded plane per channel (rows
//!   `wq` words apart, `pw` zeros then the row's pixels, `ph` zero rows above and below), and
//!   that plane into two *pixel-pair* rows: `E[j]` joins plane values `2j` and `2j + 1`, `O[j]`
//!   values `2j + 1` and `2j + 2`. A tap reads the plane at a fixed offset from the output's
//!   virtual column (`q + ky · wq + kx`), so an even offset reads whole pairs of E and an odd
//!   one of O, in place.
//! - `dy` is rounded into pixel pairs, 64 output channels per pair step (its virtual columns
//!   past the output row, `ox ≥ out_w`, zero, so they add nothing).
//! - Each kernel call adds [`KC`] pairs of one image to a `PIX_MR × 64` tile of one tap's dW,
//!   accumulating in place (one f32 chain per element over the images of a range, in order);
//!   fixed ranges of images, as many as [`ranges`] gives for the geometry, sum into their own
//!   dW, then are added in order. So the bits depend on neither the thread count nor the path:
//!   the portable and AVX512-BF16 kernels agree to the bit.
//!
//! Turned the other way (output channels broadcast, the input's pairs across the lanes) the
//! input had to be transposed to channel-minor words twice, once per copy: packing took 40 %
//! of the call on layer 1 at 128×171.

use super::pack_pairs::{round_row, simd_for};
use crate::bf16::{pixels_kernel, PIX_MR};
use crate::geom::Conv2dGeom;
use crate::micro::Micro;
use rayon::prelude::*;

/// Output channels per kernel call: the lanes of four vectors.
const LANES: usize = 64;
/// Pixel pairs per kernel call: their dy (32 KiB) stays in L1 for every tap and channel tile.
const KC: usize = 128;

/// Whether the route runs `g`: stride 1, padding below the kernel, output channels in 64s.
pub(crate) fn applies(g: &Conv2dGeom, mk: &Micro) -> bool {
    mk.pairs
        && (g.sh, g.sw) == (1, 1)
        && g.ph < g.kh
        && g.pw < g.kw
        && g.c_out.is_multiple_of(LANES)
        && g.c_in > 0
        && g.n > 0
        && g.out_h() > 0
        && g.out_w() > 0
}

/// The ranges of images summed apart: a function of the geometry alone (so of neither the
/// thread count nor the path), at most 4.
pub(crate) fn ranges(g: &Conv2dGeom) -> usize {
    g.n.min(4)
}

/// Where the pair rows put an image.
#[derive(Clone, Copy)]
struct Layout {
    wq: usize,
    /// Pixel pairs of the output's virtual columns.
    kp: usize,
    /// Pairs in each of E and O.
    pairs: usize,
}

impl Layout {
    fn of(g: &Conv2dGeom) -> Layout {
        let wq = g.w + g.pw.max(g.kw - 1 - g.pw);
        let kp = (g.out_h() * wq).div_ceil(2);
        // The last step reads pair kp − 1 + ((kh − 1)·wq + kw − 1) / 2 of E or O.
        let reach = kp + ((g.kh - 1) * wq + g.kw - 1) / 2 + 1;
        let pairs = reach.max(((g.h + 2 * g.ph) * wq).div_ceil(2));
        Layout { wq, kp, pairs }
    }
}

/// The pair word of two bf16 values, the first (K order) high.
fn word(hi: u16, lo: u16) -> u32 {
    (hi as u32) << 16 | lo as u32
}

/// Image `img`'s E and O rows of every input channel (`[ci][E | O][pairs]`). Each plane is
/// rounded once (`plane`: scratch of `2 · pairs + 1` values whose padding stays zero).
fn input_pairs(
    g: &Conv2dGeom,
    lay: Layout,
    x: &[f32],
    img: usize,
    plane: &mut [u16],
    out: &mut [u32],
    simd: bool,
) {
    let hw = g.h * g.w;
    // Rounded a whole channel at a time: row by row, the calls cost more than the rounding.
    let mut r16 = vec![0u16; hw];
    for (ci, eo) in out.chunks_exact_mut(2 * lay.pairs).enumerate() {
        round_row(&x[(img * g.c_in + ci) * hw..][..hw], &mut r16, simd);
        for (iy, row) in r16.chunks_exact(g.w).enumerate() {
            plane[(iy + g.ph) * lay.wq + g.pw..][..g.w].copy_from_slice(row);
        }
        let (e, o) = eo.split_at_mut(lay.pairs);
        for (j, (e, o)) in e.iter_mut().zip(o).enumerate() {
            *e = word(plane[2 * j], plane[2 * j + 1]);
            *o = word(plane[2 * j + 1], plane[2 * j + 2]);
        }
    }
}

/// Image `img`'s dy as pixel pairs, 64 output channels per step (`c_out / 64` blocks of
/// `kp · 64` words). `vc`: scratch of `2 · kp` values whose columns past a row stay zero.
fn dy_pairs(
    g: &Conv2dGeom,
    lay: Layout,
    dy: &[f32],
    img: usize,
    vc: &mut [u16],
    out: &mut [u32],
    simd: bool,
) {
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut r16 = vec![0u16; oh * ow];
    for (cb, block) in out.chunks_exact_mut(lay.kp * LANES).enumerate() {
        for j in 0..LANES {
            let co = cb * LANES + j;
            round_row(
                &dy[(img * g.c_out + co) * oh * ow..][..oh * ow],
                &mut r16,
                simd,
            );
            for (oy, row) in r16.chunks_exact(ow).enumerate() {
                vc[oy * lay.wq..][..ow].copy_from_slice(row);
            }
            for (p, step) in block.chunks_exact_mut(LANES).enumerate() {
                step[j] = word(vc[2 * p], vc[2 * p + 1]);
            }
        }
    }
}

/// `dw` (c_out × c_in × kh × kw) of `x` and `dy` in bf16, overwritten. Needs
/// [`applies`]`(g, mk)`.
pub(crate) fn backward_weight(mk: &Micro, g: &Conv2dGeom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    assert!(
        applies(g, mk),
        "implicit backward-weight: geometry not supported"
    );
    let lay = Layout::of(g);
    let (taps, cin, cout) = (g.kh * g.kw, g.c_in, g.c_out);
    // Input channels padded to whole tiles: a short tile's spare rows read channel 0 and
    // sum into rows that are dropped.
    let cpad = cin.div_ceil(PIX_MR) * PIX_MR;
    let len = taps * cpad * cout;
    let nr = ranges(g);
    let per = g.n.div_ceil(nr);
    // Tap t reads the plane `offset(t)` values on: step p reads pair p + offset / 2 of E (an
    // even offset) or O (an odd one), so one run of offsets serves every tap.
    let offset = |t: usize| (t / g.kw) * lay.wq + t % g.kw;
    let offs: Vec<u32> = (0..lay.pairs as u32).collect();
    let kernel = pixels_kernel(mk);
    let simd = simd_for(mk);
    let mut parts = vec![0f32; nr * len];
    parts
        .par_chunks_mut(len)
        .enumerate()
        .for_each(|(ri, part)| {
            let mut xb = vec![0u32; 2 * lay.pairs * cin];
            let mut db = vec![0u32; lay.kp * cout];
            let mut plane = vec![0u16; 2 * lay.pairs + 1];
            let mut vc = vec![0u16; 2 * lay.kp];
            for img in ri * per..((ri + 1) * per).min(g.n) {
                input_pairs(g, lay, x, img, &mut plane, &mut xb, simd);
                dy_pairs(g, lay, dy, img, &mut vc, &mut db, simd);
                for p0 in (0..lay.kp).step_by(KC) {
                    let kp = KC.min(lay.kp - p0);
                    for t in 0..taps {
                        let (odd, o) = (offset(t) % 2, p0 + offset(t) / 2);
                        assert!(
                            o + kp <= lay.pairs,
                            "implicit backward-weight: reads past a row"
                        );
                        for c0 in (0..cin).step_by(PIX_MR) {
                            let rows: [*const u32; PIX_MR] = std::array::from_fn(|r| {
                                let ci = if c0 + r < cin { c0 + r } else { 0 };
                                xb[(2 * ci + odd) * lay.pairs..].as_ptr()
                            });
                            for cb in 0..cout / LANES {
                                // SAFETY: each row pointer starts an E or O row of `pairs`
                                // words, read at o .. o + kp (asserted inside); block cb of
                                // `db` holds kp·64 words from step p0; the tile is PIX_MR rows
                                // of 64 floats of tap t's block of `part`, rows cout apart,
                                // owned by this range.
                                unsafe {
                                    kernel(
                                        kp,
                                        rows.as_ptr(),
                                        offs.as_ptr().add(o),
                                        db.as_ptr().add((cb * lay.kp + p0) * LANES),
                                        part.as_mut_ptr().add((t * cpad + c0) * cout + cb * LANES),
                                        cout,
                                        true,
                                    );
                                }
                            }
                        }
                    }
                }
            }
        });
    let parts = &parts;
    dw.par_chunks_mut(cin * taps)
        .enumerate()
        .for_each(|(co, row)| {
            for (i, o) in row.iter_mut().enumerate() {
                let (ci, t) = (i / taps, i % taps);
                let at = (t * cpad + ci) * cout + co;
                *o = parts[at];
                for r in 1..nr {
                    *o += parts[r * len + at];
                }
            }
        });
}

/// Whether [`conv2d_backward_weight_implicit`] runs `g` on pair kernel `mk`: stride 1,
/// padding below the kernel, output channels in blocks of 64.
pub fn backward_weight_implicit_applies(g: &Conv2dGeom, mk: &Micro) -> bool {
    applies(g, mk)
}

/// The bf16 backward-weight as an implicit GEMM over pixel pairs (this module), on pair
/// kernel `mk`: the same bits on every path and thread count. Panics unless
/// [`backward_weight_implicit_applies`].
pub fn conv2d_backward_weight_implicit(
    mk: &Micro,
    g: &Conv2dGeom,
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
) {
    g.check_lens(x.len(), dw.len(), dy.len(), ["x", "dw", "dy"]);
    backward_weight(mk, g, x, dy, dw)
}
