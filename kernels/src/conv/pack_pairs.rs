//! The bf16 forward's B panels written straight as pairs, from one bf16 copy of the input.
//!
//! The f32 route packs each panel as f32 im2col rows and then rounds them in place
//! ([`to_pairs`]): every input value is rounded once per tap that reads it (9 times for a 3×3
//! layer), and the im2col copies of a few pixels each cost more than the GEMM they feed
//! (a bf16 step of layer 1 spent 57 % of its time packing, 37 % in the kernel). Here the input
//! is rounded once into planes padded by the convolution's padding ([`Bf16Input`]), so every
//! tap of every output column reads inside the copy, and a pair step of a panel is two
//! shifted reads of 16-bit values joined into words, 16 columns per instruction on AVX-512.
//! Same bits as [`pack_cols`] + [`to_pairs`] (a unit test compares them on every path).

use super::pack::{pack_cols, segments, Seg};
use crate::bf16::f32_to_bf16;
use crate::bf16::pairs::{to_pairs, Operand};
use crate::geom::Conv2dGeom;
use crate::micro::{Isa, Micro};
use rayon::prelude::*;

/// bf16 words past the last plane, so the stride-2 reads (two values per 32-bit load) may
/// read one value past a row's last column even at the end of the copy.
const SLACK: usize = 64;
/// The B pad of an odd K (see [`Operand`]): `+0 × −0` leaves every sum unchanged.
const PAD: u32 = 0x8000;

/// The input of a forward rounded to bf16, each plane inside a zero border of the layer's
/// padding.
pub(crate) struct Bf16Input {
    v: Vec<u16>,
    /// Padded plane width and image size, in values.
    wp: usize,
    img: usize,
    /// Per K row `(c, ky, kx)`, where its value for output column 0 sits in a plane.
    taps: Vec<usize>,
    simd: bool,
}

/// Whether the AVX-512 moves run for pair kernel `mk` (the portable path stays scalar, so
/// Miri and `LIEPOSENET_ISA=portable` see only scalar code).
pub(crate) fn simd_for(mk: &Micro) -> bool {
    #[cfg(target_arch = "x86_64")]
    if mk.isa == Isa::Avx512 {
        return is_x86_feature_detected!("avx512bw") && is_x86_feature_detected!("avx512vl");
    }
    let _ = mk;
    false
}

impl Bf16Input {
    /// Rounds `x` (geometry `g`) into padded planes, one task per plane.
    pub(crate) fn new(g: &Conv2dGeom, mk: &Micro, x: &[f32]) -> Bf16Input {
        assert_eq!(x.len(), g.x_len(), "bf16 input: x");
        let (hp, wp) = (g.h + 2 * g.ph, g.w + 2 * g.pw);
        let plane = hp * wp;
        let img = g.c_in * plane;
        let simd = simd_for(mk);
        let mut v = vec![0u16; g.n * img + SLACK];
        let hw = g.h * g.w;
        if hw > 0 {
            v[..g.n * img]
                .par_chunks_mut(plane)
                .zip(x.par_chunks(hw))
                .for_each(|(d, s)| {
                    for (y, row) in s.chunks_exact(g.w).enumerate() {
                        round_row(row, &mut d[(y + g.ph) * wp + g.pw..][..g.w], simd);
                    }
                });
        }
        let taps = (0..g.c_in * g.kh * g.kw)
            .map(|r| {
                let (ci, ky, kx) = (r / (g.kh * g.kw), (r / g.kw) % g.kh, r % g.kw);
                ci * plane + ky * wp + kx
            })
            .collect();
        Bf16Input {
            v,
            wp,
            img,
            taps,
            simd,
        }
    }

    /// The B panel of columns `c0..c1` (at most `nr`) as pairs into `dst` (one f32-sized panel
    /// of `kk · nr` words; the first `ceil(kk / 2) · nr` are written), exactly what
    /// [`pack_cols`] + [`to_pairs`] write there.
    pub(crate) fn pack_panel(
        &self,
        g: &Conv2dGeom,
        nr: usize,
        (c0, c1): (usize, usize),
        segs: &mut Vec<Seg>,
        dst: &mut [f32],
    ) {
        let kk = g.c_in * g.kh * g.kw;
        assert!(
            dst.len() >= kk * nr && c1 - c0 <= nr,
            "bf16 pack: panel size"
        );
        assert_eq!(self.taps.len(), kk, "bf16 pack: another geometry");
        segments(g, c0, c1, segs);
        // Each segment's first column as read by tap (0, 0, 0), from the copy's start, its
        // column in the panel and its length.
        let runs = segs.iter().map(|s| Run {
            origin: s.img * self.img + s.oy * g.sh * self.wp + s.ox0 * g.sw,
            col: s.col - c0,
            len: s.len,
        });
        let mut buf = [Run::default(); MAX_RUNS];
        let mut n = 0;
        for r in runs {
            buf[n] = r;
            n += 1;
            if n == MAX_RUNS {
                self.join(g.sw, &buf[..n], dst, nr);
                n = 0;
            }
        }
        self.join(g.sw, &buf[..n], dst, nr);
        let used = c1 - c0;
        for p in 0..kk.div_ceil(2) {
            let fill = if 2 * p + 1 < kk { 0 } else { PAD };
            for w in &mut dst[p * nr + used..(p + 1) * nr] {
                *w = f32::from_bits(fill);
            }
        }
    }

    /// Every pair row of `dst` over the columns of `runs`.
    fn join(&self, sw: usize, runs: &[Run], dst: &mut [f32], nr: usize) {
        let v = self.v.as_ptr();
        let d = dst.as_mut_ptr() as *mut u32;
        debug_assert!(runs.iter().all(|r| r.col + r.len <= nr));
        // SAFETY: every tap of every output column lies inside the padded copy (plus SLACK
        // for stride-2 reads); the panel's rows 0..ceil(K / 2) hold nr words each and the
        // runs' columns lie below nr (checked by `pack_panel`'s caller contract above).
        #[cfg(target_arch = "x86_64")]
        if self.simd && sw <= 2 && runs.iter().all(|r| r.len <= 64) {
            return unsafe { avx512::join_rows(v, &self.taps, sw, runs, d, nr) };
        }
        for (p, pair) in self.taps.chunks(2).enumerate() {
            for r in runs {
                for t in 0..r.len {
                    // SAFETY: as above.
                    unsafe {
                        let at = |tap: usize| *v.add(tap + r.origin + t * sw) as u32;
                        let l = pair.get(1).map_or(PAD, |&tl| at(tl));
                        *d.add(p * nr + r.col + t) = at(pair[0]) << 16 | l;
                    }
                }
            }
        }
    }
}

/// Segments handed to one [`Bf16Input::join`] (a panel has more only on planes narrower
/// than a few pixels).
const MAX_RUNS: usize = 16;

/// One segment of a panel: output columns `col..col + len` of the panel, whose first value
/// for tap (0, 0, 0) sits at `origin` in the copy.
#[derive(Clone, Copy, Default)]
struct Run {
    origin: usize,
    col: usize,
    len: usize,
}

/// The forward's B panels of columns `j0..j1` into `out`: from `xb` when the pair kernel has
/// one, else packed in f32 (and turned into pairs on a pair kernel).
pub(crate) fn pack_b(
    g: &Conv2dGeom,
    mk: &Micro,
    x: &[f32],
    xb: Option<&Bf16Input>,
    (j0, j1): (usize, usize),
    segs: &mut Vec<Seg>,
    out: &mut [f32],
) {
    let kk = g.c_in * g.kh * g.kw;
    match xb {
        None => {
            pack_cols(g, mk.nr, x, (j0, j1), segs, out);
            to_pairs(mk, out, kk, Operand::B);
        }
        Some(xb) => {
            for (q, c0) in (j0..j1).step_by(mk.nr).enumerate() {
                let c1 = (c0 + mk.nr).min(j1);
                xb.pack_panel(
                    g,
                    mk.nr,
                    (c0, c1),
                    segs,
                    &mut out[q * kk * mk.nr..][..kk * mk.nr],
                );
            }
        }
    }
}

/// The forward's A panels of the `m × kk` row-major weights `w` (rows scaled by `scale`),
/// as pairs: exactly what packing them in f32, scaling and [`to_pairs`] give, in two passes
/// instead of three. Each row is rounded straight into its pair words (row-major, one task per
/// row), then the words are moved into panels by the kernel's register transposes (pure
/// 32-bit data movement). On layer 4 (2.4 M weights, 192 columns at 64×85) the three passes
/// took as long as the GEMM.
pub(crate) fn pack_weight_pairs(
    mk: &Micro,
    m: usize,
    kk: usize,
    w: &[f32],
    scale: Option<&[f32]>,
) -> Vec<f32> {
    assert!(mk.pairs && w.len() >= m * kk, "bf16 weights: shape");
    let kp = kk.div_ceil(2);
    let simd = simd_for(mk);
    let mut words = vec![0u32; m * kp];
    if kp > 0 {
        words.par_chunks_mut(kp).enumerate().for_each(|(i, d)| {
            let s = scale.map_or(1.0, |s| s[i]);
            pair_row(&w[i * kk..][..kk], s, scale.is_some(), d, simd);
        });
    }
    panels_of_words(mk, m, kk, &words)
}

/// A panels (pair kernel `mk`) of `m` rows of `ceil(kk / 2)` pair words (row-major), moved by
/// the kernel's register transposes (pure 32-bit data movement).
pub(crate) fn panels_of_words(mk: &Micro, m: usize, kk: usize, words: &[u32]) -> Vec<f32> {
    let (mr, kp) = (mk.mr, kk.div_ceil(2));
    assert_eq!(words.len(), m * kp, "bf16 weights: words");
    let mut out = vec![0f32; mk.packed_a_len(m, kk)];
    if kk == 0 {
        return out;
    }
    out.par_chunks_mut(kk * mr)
        .enumerate()
        .for_each(|(q, panel)| {
            let rows = mr.min(m - q * mr);
            // SAFETY: rows q·mr.. of `words` (kp words each) are read; the panel's first kp·mr
            // floats are written (pair words, as the pair kernels read them).
            unsafe {
                let src = words.as_ptr().add(q * mr * kp) as *const f32;
                mk.pack_t(src, kp, rows, kp, panel.as_mut_ptr(), mr);
            }
        });
    out
}

/// One weight row (times `s` when `scaled`) as pair words: `d[p] = bf16(r[2p]) << 16 |
/// bf16(r[2p + 1])`, the A pad (+0) past an odd end.
fn pair_row(r: &[f32], s: f32, scaled: bool, d: &mut [u32], simd: bool) {
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: `simd` is only set with AVX-512F, BW and VL; d holds ceil(len / 2) words.
        return unsafe { avx512::pair_row(r, s, scaled, d) };
    }
    let _ = simd;
    let v = |k: usize| {
        r.get(k)
            .map_or(0, |&x| f32_to_bf16(if scaled { x * s } else { x }) as u32)
    };
    for (p, dp) in d.iter_mut().enumerate() {
        *dp = v(2 * p) << 16 | v(2 * p + 1);
    }
}

/// Two rows of channels `hi` and `lo` rounded to bf16 and joined into pair words
/// (`bf16(hi[i]) << 16 | bf16(lo[i])`); without `lo` its half is the B pad `−0`.
pub(crate) fn pair_planes_row(hi: &[f32], lo: Option<&[f32]>, d: &mut [u32], simd: bool) {
    assert!(hi.len() == d.len() && lo.is_none_or(|l| l.len() == d.len()));
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: `simd` is only set with AVX-512F, BW and VL; the lengths are equal.
        return unsafe { avx512::pair_planes_row(hi, lo, d) };
    }
    let _ = simd;
    for (i, o) in d.iter_mut().enumerate() {
        let l = lo.map_or(PAD, |l| f32_to_bf16(l[i]) as u32);
        *o = (f32_to_bf16(hi[i]) as u32) << 16 | l;
    }
}

/// [`pair_planes_row`] of every `stride`-th value from `start`: `d[i]` joins `hi[start + i ·
/// stride]` and `lo[..]` there (a stride-2 layer's phases).
pub(crate) fn pair_planes_row_strided(
    hi: &[f32],
    lo: Option<&[f32]>,
    start: usize,
    stride: usize,
    d: &mut [u32],
    simd: bool,
) {
    if d.is_empty() {
        return;
    }
    let end = start + (d.len() - 1) * stride + 1;
    assert!(end <= hi.len() && lo.is_none_or(|l| l.len() == hi.len()));
    if stride == 1 {
        return pair_planes_row(&hi[start..end], lo.map(|l| &l[start..end]), d, simd);
    }
    #[cfg(target_arch = "x86_64")]
    if simd && stride == 2 {
        // SAFETY: `simd` is only set with AVX-512F, BW and VL; the reads end before `end`.
        return unsafe {
            avx512::pair_planes_row_2(&hi[start..end], lo.map(|l| &l[start..end]), d)
        };
    }
    for (i, o) in d.iter_mut().enumerate() {
        let k = start + i * stride;
        let l = lo.map_or(PAD, |l| f32_to_bf16(l[k]) as u32);
        *o = (f32_to_bf16(hi[k]) as u32) << 16 | l;
    }
}

/// One input row rounded to bf16 ([`f32_to_bf16`]).
pub(crate) fn round_row(src: &[f32], dst: &mut [u16], simd: bool) {
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: `simd` is only set with AVX-512F, BW and VL; the slices have equal lengths.
        return unsafe { avx512::round_row(src, dst) };
    }
    let _ = simd;
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = f32_to_bf16(s);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Run, PAD};
    use crate::bf16::pairs::avx512 as pairs;
    use core::arch::x86_64::*;

    /// The first `n` (≤ 16) lanes.
    #[inline(always)]
    fn lanes(n: usize) -> __mmask16 {
        if n >= 16 {
            0xFFFF
        } else {
            (1u16 << n) - 1
        }
    }

    /// 16 words of one pair row at `d` from the values at `hi` and `lo` (stride `sw`, 1 or
    /// 2) under `m`.
    ///
    /// # Safety
    /// AVX-512F, BW and VL; the lanes under `m` readable (one value past for stride 2) and
    /// writable.
    #[inline(always)]
    unsafe fn join16(hi: *const u16, lo: Option<*const u16>, sw: usize, m: __mmask16, d: *mut u32) {
        // SAFETY: forwarded.
        unsafe {
            let (h, l) = if sw == 1 {
                let h = _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(m, hi.cast()));
                let l = match lo {
                    Some(lo) => _mm512_cvtepu16_epi32(_mm256_maskz_loadu_epi16(m, lo.cast())),
                    None => _mm512_set1_epi32(PAD as i32),
                };
                (h, l)
            } else {
                // A 32-bit load at an even value holds it in its low half.
                let h = _mm512_maskz_loadu_epi32(m, hi.cast());
                let l = match lo {
                    Some(lo) => _mm512_and_si512(
                        _mm512_maskz_loadu_epi32(m, lo.cast()),
                        _mm512_set1_epi32(0xFFFF),
                    ),
                    None => _mm512_set1_epi32(PAD as i32),
                };
                (h, l)
            };
            let w = _mm512_or_si512(_mm512_slli_epi32::<16>(h), l);
            _mm512_mask_storeu_epi32(d.cast(), m, w);
        }
    }

    /// [`super::Bf16Input::join`] for strides 1 and 2 and runs of at most 64 columns, 16
    /// per step, row by row (so each panel row is written whole before the next).
    ///
    /// # Safety
    /// As the safe caller's comment says, with AVX-512F, BW and VL.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn join_rows(
        v: *const u16,
        taps: &[usize],
        sw: usize,
        runs: &[Run],
        d: *mut u32,
        nr: usize,
    ) {
        let full = taps.len() / 2;
        // SAFETY: the caller's contract, per row, run and chunk (chunk c covers 16c..).
        unsafe {
            for p in 0..=full {
                let hi = match taps.get(2 * p) {
                    Some(&t) => v.add(t),
                    None => break,
                };
                let lo = taps.get(2 * p + 1).map(|&t| v.add(t));
                let row = d.add(p * nr);
                for r in runs {
                    let mut c = 0;
                    while c < r.len {
                        let m = lanes(r.len - c);
                        let o = r.origin + c * sw;
                        join16(hi.add(o), lo.map(|l| l.add(o)), sw, m, row.add(r.col + c));
                        c += 16;
                    }
                }
            }
        }
    }

    /// [`super::pair_row`], 16 words (32 values) per step.
    ///
    /// # Safety
    /// AVX-512F, BW and VL; `d.len() == r.len().div_ceil(2)`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn pair_row(r: &[f32], s: f32, scaled: bool, d: &mut [u32]) {
        assert_eq!(d.len(), r.len().div_ceil(2));
        let cvt = pairs::has_cvt();
        let evens = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odds = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        let sv = _mm512_set1_ps(s);
        let mut k = 0;
        while k < r.len() {
            let (ma, mb) = (lanes(r.len() - k), lanes(r.len().saturating_sub(k + 16)));
            // SAFETY: lanes under the masks lie inside `r`; masked-off lanes read as +0,
            // which rounds to the A pad; `cvt` from `has_cvt`.
            unsafe {
                let load = |m: __mmask16, at: usize| {
                    let v = _mm512_maskz_loadu_ps(m, r.as_ptr().add(at));
                    let v = if scaled {
                        _mm512_maskz_mul_ps(m, v, sv)
                    } else {
                        v
                    };
                    _mm512_castps_si512(v)
                };
                let (a, b) = (load(ma, k), load(mb, k + 16));
                let hi = _mm512_permutex2var_epi32(a, evens, b);
                let lo = _mm512_permutex2var_epi32(a, odds, b);
                let w = pairs::join(hi, lo, cvt);
                let mw = lanes((r.len() - k).div_ceil(2));
                _mm512_mask_storeu_epi32(d.as_mut_ptr().add(k / 2).cast(), mw, w);
            }
            k += 32;
        }
    }

    /// [`super::pair_planes_row`], 16 words per step.
    ///
    /// # Safety
    /// AVX-512F, BW and VL; the slices have equal lengths.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn pair_planes_row(hi: &[f32], lo: Option<&[f32]>, d: &mut [u32]) {
        let (pad, cvt) = (pairs::pad_bits(PAD), pairs::has_cvt());
        let mut t = 0;
        while t < d.len() {
            let m = lanes(d.len() - t);
            // SAFETY: lanes under `m` lie inside every slice; `cvt` from `has_cvt`.
            unsafe {
                let load = |p: *const f32| _mm512_maskz_loadu_epi32(m, p.cast());
                let a = load(hi.as_ptr().add(t));
                let b = lo.map_or(pad, |l| load(l.as_ptr().add(t)));
                let w = pairs::join(a, b, cvt);
                _mm512_mask_storeu_epi32(d.as_mut_ptr().add(t).cast(), m, w);
            }
            t += 16;
        }
    }

    /// [`super::pair_planes_row_strided`] at stride 2 from the slices' start (`hi.len() ==
    /// 2 · d.len() − 1`), 16 words per step.
    ///
    /// # Safety
    /// AVX-512F, BW and VL; the lengths as said.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn pair_planes_row_2(hi: &[f32], lo: Option<&[f32]>, d: &mut [u32]) {
        assert_eq!(hi.len(), 2 * d.len() - 1);
        let evens = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let (pad, cvt) = (pairs::pad_bits(PAD), pairs::has_cvt());
        let mut t = 0;
        while t < d.len() {
            let n = hi.len() - 2 * t;
            let (ma, mb) = (lanes(n), lanes(n.saturating_sub(16)));
            // SAFETY: lanes under the masks lie inside the slices (values 2t .. 2t + n);
            // `cvt` from `has_cvt`.
            unsafe {
                let even = |p: *const f32| {
                    let a = _mm512_maskz_loadu_epi32(ma, p.add(2 * t).cast());
                    let b = _mm512_maskz_loadu_epi32(mb, p.add(2 * t + 16).cast());
                    _mm512_permutex2var_epi32(a, evens, b)
                };
                let a = even(hi.as_ptr());
                let b = lo.map_or(pad, |l| even(l.as_ptr()));
                let w = pairs::join(a, b, cvt);
                let m = lanes(d.len() - t);
                _mm512_mask_storeu_epi32(d.as_mut_ptr().add(t).cast(), m, w);
            }
            t += 16;
        }
    }

    /// [`super::round_row`], 16 values per step.
    ///
    /// # Safety
    /// AVX-512F, BW and VL; `src.len() == dst.len()`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn round_row(src: &[f32], dst: &mut [u16]) {
        assert_eq!(src.len(), dst.len());
        let mut t = 0;
        while t < src.len() {
            let m = lanes(src.len() - t);
            // SAFETY: lanes under `m` lie inside both slices.
            unsafe {
                let u = _mm512_maskz_loadu_epi32(m, src.as_ptr().add(t).cast());
                let r = pairs::round(u);
                _mm512_mask_cvtepi32_storeu_epi16(dst.as_mut_ptr().add(t).cast(), m, r);
            }
            t += 16;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testdata::fill;

    /// The weight pairs equal packing in f32, scaling and rounding the panels, with and
    /// without a scale, for odd and even K and row counts off the panel height.
    #[test]
    fn weight_pairs_match_the_f32_route() {
        let mut kernels = vec![crate::bf16::micro_on(crate::bf16::Bf16Path::Portable)];
        if crate::bf16::Bf16Path::Avx512Bf16.supported() {
            kernels.push(crate::bf16::micro_on(crate::bf16::Bf16Path::Avx512Bf16));
        }
        for mk in kernels {
            for (m, kk) in [(1, 1), (8, 9), (13, 27), (16, 64), (5, 33), (64, 147)] {
                let mut w = fill(m * kk, 11);
                w[0] = 1.0 + 2f32.powi(-8);
                w[kk / 2] = f32::NAN;
                let scale: Vec<f32> = (0..m).map(|i| 0.5 + i as f32 * 0.375).collect();
                for sc in [None, Some(&scale[..])] {
                    let mut want = vec![0f32; mk.packed_a_len(m, kk)];
                    mk.pack_a(m, kk, &w, kk, 1, &mut want);
                    if let Some(s) = sc {
                        for (q, panel) in want.chunks_mut(kk * mk.mr).enumerate() {
                            for step in panel.chunks_exact_mut(mk.mr) {
                                for (l, v) in step.iter_mut().enumerate() {
                                    if let Some(&f) = s.get(q * mk.mr + l) {
                                        *v *= f;
                                    }
                                }
                            }
                        }
                    }
                    to_pairs(mk, &mut want, kk, Operand::A);
                    let got = pack_weight_pairs(mk, m, kk, &w, sc);
                    let used = kk.div_ceil(2) * mk.mr;
                    for (a, b) in want.chunks(kk * mk.mr).zip(got.chunks(kk * mk.mr)) {
                        let bits =
                            |v: &[f32]| v[..used].iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(
                            bits(a),
                            bits(b),
                            "{} m {m} kk {kk} scaled {}",
                            mk.isa.name(),
                            sc.is_some()
                        );
                    }
                }
            }
        }
    }

    /// The panels from the bf16 copy equal the f32 route's, on every pair kernel this CPU
    /// runs, for strides 1 and 2 and 3, paddings, odd and even K, 1×1 and 7×7 kernels, and
    /// column ranges that span images and end in partial panels.
    #[test]
    fn panels_match_the_f32_route() {
        let mut kernels = vec![crate::bf16::micro_on(crate::bf16::Bf16Path::Portable)];
        if crate::bf16::Bf16Path::Avx512Bf16.supported() {
            kernels.push(crate::bf16::micro_on(crate::bf16::Bf16Path::Avx512Bf16));
        }
        let geoms = [
            // (n, c_in, h, w, k, s, p)
            (2, 3, 9, 11, 3, 1, 1),
            (3, 2, 7, 5, 3, 2, 1),
            (2, 3, 13, 10, 7, 2, 3),
            (2, 5, 6, 7, 1, 2, 0),
            (2, 4, 5, 5, 3, 1, 0),
            (1, 3, 8, 9, 3, 3, 1),
            (4, 1, 2, 3, 3, 1, 1),
        ];
        for mk in kernels {
            for &(n, c_in, h, w, k, s, p) in &geoms {
                let g = Conv2dGeom {
                    n,
                    c_in,
                    h,
                    w,
                    c_out: 4,
                    kh: k,
                    kw: k,
                    sh: s,
                    sw: s,
                    ph: p,
                    pw: p,
                };
                let mut x = fill(g.x_len(), 7);
                // Values that round differently (ties, denormals, NaN) and signed zeros.
                let special = [
                    1.0 + 2f32.powi(-8),
                    -0.0,
                    1e-40,
                    f32::NAN,
                    -3.0 - 2f32.powi(-7),
                ];
                for (i, v) in x.iter_mut().enumerate().step_by(5) {
                    *v = special[i / 5 % special.len()];
                }
                let xb = Bf16Input::new(&g, mk, &x);
                let kk = g.c_in * k * k;
                let nt = g.n * g.out_h() * g.out_w();
                for (j0, j1) in [(0, nt), (1, nt), (nt / 3, nt - 2), (nt - 1, nt)] {
                    let len = mk.packed_b_len(kk, j1 - j0);
                    let (mut a, mut b) = (vec![0f32; len], vec![0f32; len]);
                    let mut segs = Vec::new();
                    pack_b(&g, mk, &x, None, (j0, j1), &mut segs, &mut a);
                    pack_b(&g, mk, &x, Some(&xb), (j0, j1), &mut segs, &mut b);
                    let used = kk.div_ceil(2) * mk.nr;
                    for (q, (pa, pb)) in a.chunks(kk * mk.nr).zip(b.chunks(kk * mk.nr)).enumerate()
                    {
                        let (pa, pb): (Vec<u32>, Vec<u32>) = (
                            pa[..used].iter().map(|v| v.to_bits()).collect(),
                            pb[..used].iter().map(|v| v.to_bits()).collect(),
                        );
                        assert_eq!(pa, pb, "{} {g:?} cols {j0}..{j1} panel {q}", mk.isa.name());
                    }
                }
            }
        }
    }
}
