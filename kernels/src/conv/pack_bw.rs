//! Backward-weight's operands straight as bf16 pairs, for the pair kernels: `dW = dy · col(x)ᵀ`
//! with K = pixels, so a pair is two consecutive pixels. The f32 route packed both operands in
//! f32 (the im2col rows copied a few pixels at a time), then rounded the panels in place; on
//! layer 1 of ResNet34 that packing took 55 % of a bf16 backward-weight. Here `x` is rounded
//! once into the forward's padded copy ([`Bf16Input`]) and `dy` once into a bf16 copy; each
//! operand row (a channel of `dy`, or one tap `(c, ky, kx)` of `x`) is gathered over the
//! chunk's pixels as 16-bit values, joined into pair words, and the words moved into panels by
//! the kernel's register transposes. Same bits in every real lane as the f32 route (a unit
//! test compares the gradients).

use super::pack::{image_runs, segments, Seg};
use super::pack_pairs::{round_row, simd_for, Bf16Input};
use crate::geom::Conv2dGeom;
use crate::micro::Micro;
use rayon::prelude::*;

/// The B pad of an odd K (see `bf16::pairs::Operand`); A's is +0.
const B_PAD: u16 = 0x8000;

/// `x` and `dy` of one backward-weight, rounded to bf16 once.
pub(crate) struct BwInputs {
    x: Bf16Input,
    dy: Vec<u16>,
    simd: bool,
}

/// Per-worker scratch: one operand row of 16-bit values and the pair words of a panel's rows.
#[derive(Default)]
pub(crate) struct BwScratch {
    row: Vec<u16>,
    words: Vec<u32>,
}

impl BwInputs {
    pub(crate) fn new(g: &Conv2dGeom, mk: &Micro, x: &[f32], dy: &[f32]) -> BwInputs {
        let simd = simd_for(mk);
        let mut dyb = vec![0u16; dy.len()];
        dyb.par_chunks_mut(4096)
            .zip(dy.par_chunks(4096))
            .for_each(|(d, s)| round_row(s, d, simd));
        BwInputs {
            x: Bf16Input::new(g, mk, x),
            dy: dyb,
            simd,
        }
    }

    /// The A panels (lanes = channels `c0..c1` of `dy`, pair steps over pixels `j0..j1`) and
    /// B panels (lanes = column-matrix rows `k0..k1`, the same steps) of one chunk, into `pa`
    /// and `pb` (f32-sized panels, as the pair kernels read them).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn pack(
        &self,
        g: &Conv2dGeom,
        mk: &Micro,
        (k0, k1): (usize, usize),
        (c0, c1): (usize, usize),
        (j0, j1): (usize, usize),
        segs: &mut Vec<Seg>,
        s: &mut BwScratch,
        pa: &mut [f32],
        pb: &mut [f32],
    ) {
        let p = g.out_h() * g.out_w();
        let cols = j1 - j0;
        // A: each channel's pixels are runs of one dy plane per image.
        let runs: Vec<(usize, usize, usize, usize)> = image_runs(p, j0, j1).collect();
        self.panels(mk, mk.mr, cols, (c0, c1), 0, s, pa, |co, row| {
            for &(img, q0, len, _) in &runs {
                row.extend_from_slice(&self.dy[(img * g.c_out + co) * p + q0..][..len]);
            }
        });
        // B: each tap's pixels are runs of one padded input row per output row.
        segments(g, j0, j1, segs);
        let v = self.x.values();
        self.panels(mk, mk.nr, cols, (k0, k1), B_PAD, s, pb, |r, row| {
            let tap = self.x.tap(r);
            for sg in segs.iter() {
                let o = tap + self.x.origin(g, sg);
                if g.sw == 1 {
                    row.extend_from_slice(&v[o..][..sg.len]);
                } else {
                    row.extend((0..sg.len).map(|t| v[o + t * g.sw]));
                }
            }
        });
    }

    /// Panels of `w` lanes over operand rows `r0..r1`, each row's `k` values gathered by
    /// `gather` (appending to an empty row), joined into pairs (`pad` past an odd end).
    #[allow(clippy::too_many_arguments)]
    fn panels(
        &self,
        mk: &Micro,
        w: usize,
        k: usize,
        (r0, r1): (usize, usize),
        pad: u16,
        s: &mut BwScratch,
        out: &mut [f32],
        mut gather: impl FnMut(usize, &mut Vec<u16>),
    ) {
        let kp = k.div_ceil(2);
        for (q, a) in (r0..r1).step_by(w).enumerate() {
            let b = (a + w).min(r1);
            s.words.clear();
            for r in a..b {
                s.row.clear();
                gather(r, &mut s.row);
                debug_assert_eq!(s.row.len(), k);
                s.row.push(pad);
                join_pairs(&s.row, kp, &mut s.words, self.simd);
            }
            let dst = &mut out[q * k * w..][..k * w];
            // SAFETY: `words` holds (b - a) rows of kp words (stride kp); the panel's first
            // kp · w floats are written (pair words, as the pair kernels read them).
            unsafe {
                mk.pack_t(
                    s.words.as_ptr() as *const f32,
                    kp,
                    b - a,
                    kp,
                    dst.as_mut_ptr(),
                    w,
                )
            };
        }
    }
}

/// Appends `row[2p] << 16 | row[2p + 1]` for `p < kp` to `words` (`row` holds `2 · kp`
/// values or one more).
fn join_pairs(row: &[u16], kp: usize, words: &mut Vec<u32>, simd: bool) {
    let start = words.len();
    words.resize(start + kp, 0);
    let d = &mut words[start..];
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: `simd` is only set with AVX-512F, BW and VL; row holds 2 · kp values.
        return unsafe { avx512::join_pairs(row, d) };
    }
    let _ = simd;
    for (p, dp) in d.iter_mut().enumerate() {
        *dp = (row[2 * p] as u32) << 16 | row[2 * p + 1] as u32;
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use core::arch::x86_64::*;

    /// [`super::join_pairs`], 16 words per step: a 32-bit load of two values holds the first
    /// in its low half, so the word is that load rotated by 16 bits.
    ///
    /// # Safety
    /// AVX-512F, BW and VL; `row.len() >= 2 · d.len()`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn join_pairs(row: &[u16], d: &mut [u32]) {
        assert!(row.len() >= 2 * d.len());
        let mut p = 0;
        while p < d.len() {
            let n = d.len() - p;
            let m: __mmask16 = if n >= 16 { 0xFFFF } else { (1u16 << n) - 1 };
            // SAFETY: lanes under `m` read values 2p.. < 2 · d.len() and write words p..
            unsafe {
                let v = _mm512_maskz_loadu_epi32(m, row.as_ptr().add(2 * p).cast());
                let w = _mm512_rol_epi32::<16>(v);
                _mm512_mask_storeu_epi32(d.as_mut_ptr().add(p).cast(), m, w);
            }
            p += 16;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bf16::pairs::{to_pairs, Operand};
    use crate::conv::pack::{pack_channels_t, pack_cols_t};
    use crate::testdata::fill;

    /// Both operands' panels equal the f32 route's (f32 packing, then rounding in place) in
    /// every real lane, on every pair kernel this CPU runs: strides 1 and 2, 1×1, 3×3 and 7×7,
    /// odd and even chunks (the K pad), chunks spanning images, channel and row ranges off the
    /// panel sizes, and values that round to ties, denormals and NaN.
    #[test]
    fn panels_match_the_f32_route() {
        let mut kernels = vec![crate::bf16::micro_on(crate::bf16::Bf16Path::Portable)];
        if crate::bf16::Bf16Path::Avx512Bf16.supported() {
            kernels.push(crate::bf16::micro_on(crate::bf16::Bf16Path::Avx512Bf16));
        }
        let geoms = [
            // (n, c_in, h, w, c_out, k, s, p)
            (2, 3, 9, 11, 10, 3, 1, 1),
            (3, 2, 7, 5, 9, 3, 2, 1),
            (2, 3, 13, 10, 5, 7, 2, 3),
            (2, 5, 6, 7, 17, 1, 2, 0),
        ];
        for mk in kernels {
            for &(n, c_in, h, w, c_out, k, s, p) in &geoms {
                let g = Conv2dGeom {
                    n,
                    c_in,
                    h,
                    w,
                    c_out,
                    kh: k,
                    kw: k,
                    sh: s,
                    sw: s,
                    ph: p,
                    pw: p,
                };
                let mut x = fill(g.x_len(), 3);
                let mut dy = fill(g.y_len(), 4);
                let special = [
                    1.0 + 2f32.powi(-8),
                    -0.0,
                    1e-40,
                    f32::NAN,
                    -3.0 - 2f32.powi(-7),
                ];
                for (i, v) in x.iter_mut().enumerate().step_by(7) {
                    *v = special[i / 7 % special.len()];
                }
                for (i, v) in dy.iter_mut().enumerate().step_by(5) {
                    *v = special[i / 5 % special.len()];
                }
                let b = BwInputs::new(&g, mk, &x, &dy);
                let kk = c_in * k * k;
                let nt = g.n * g.out_h() * g.out_w();
                let (mut segs, mut rows, mut s) = (Vec::new(), Vec::new(), BwScratch::default());
                for (ks, cs, js) in [
                    ((0, kk), (0, c_out), (0, nt)),
                    ((1, kk - 1), (1, c_out), (1, nt - 2)),
                    ((kk / 2, kk), (c_out / 3, c_out - 1), (nt / 3, nt / 3 + 5)),
                ] {
                    let cols = js.1 - js.0;
                    let la = mk.packed_a_len(cs.1 - cs.0, cols);
                    let lb = mk.packed_b_len(cols, ks.1 - ks.0);
                    let (mut pa, mut pb) = (vec![0f32; la], vec![0f32; lb]);
                    let (mut qa, mut qb) = (vec![0f32; la], vec![0f32; lb]);
                    b.pack(&g, mk, ks, cs, js, &mut segs, &mut s, &mut pa, &mut pb);
                    let p = g.out_h() * g.out_w();
                    pack_channels_t(mk, c_out, p, &dy, cs, js, &mut qa);
                    pack_cols_t(&g, mk, &x, ks, js, &mut segs, &mut rows, &mut qb);
                    to_pairs(mk, &mut qa, cols, Operand::A);
                    to_pairs(mk, &mut qb, cols, Operand::B);
                    let kp = cols.div_ceil(2);
                    for (got, want, lanes, n_real) in [
                        (&pa, &qa, mk.mr, cs.1 - cs.0),
                        (&pb, &qb, mk.nr, ks.1 - ks.0),
                    ] {
                        for (q, (a, b)) in got
                            .chunks(cols * lanes)
                            .zip(want.chunks(cols * lanes))
                            .enumerate()
                        {
                            for step in 0..kp {
                                for l in 0..lanes.min(n_real - q * lanes) {
                                    let (u, v) = (a[step * lanes + l], b[step * lanes + l]);
                                    assert_eq!(
                                        u.to_bits(),
                                        v.to_bits(),
                                        "{} {g:?} {ks:?} {cs:?} {js:?} panel {q} step {step} lane {l}",
                                        mk.isa.name()
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}
