//! f32 panels into bf16 pair panels, in place, for the pair microkernels ([`super::micro`]).
//!
//! The convolution drivers pack f32 panels exactly as for the f32 kernels (so every packer,
//! split and blocking is shared), then call [`to_pairs`] on each packed buffer: step pair
//! `(2p, 2p + 1)` of lane `l` becomes one 32-bit word, K element `2p` in the high half (the
//! instruction uses it first), rounded to nearest even as `vcvtneps2bf16` does
//! ([`super::f32_to_bf16`]). The pairs fill the first `ceil(k / 2)` steps of each panel;
//! the panel keeps its f32 length and stride.

use super::emu::f32_to_bf16;
use crate::micro::{Isa, Micro};

/// Which operand a panel is: it decides the bf16 that pads an odd K. A's pad is +0 and B's
/// −0, so the padding product is `+0 × −0 = −0` and leaves every accumulator unchanged (a +0
/// product would turn a −0 sum into +0), as in [`super::gemm_bf16`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Operand {
    A,
    B,
}

impl Operand {
    fn pad(self) -> u32 {
        match self {
            Operand::A => 0,
            Operand::B => 0x8000,
        }
    }
}

/// Turns every whole panel of `k` steps × `lanes` lanes in `buf` into pairs (a trailing
/// partial panel is left alone). A no-op for f32 kernels, so drivers may call it always.
pub(crate) fn to_pairs(mk: &Micro, buf: &mut [f32], k: usize, op: Operand) {
    if !mk.pairs || k == 0 {
        return;
    }
    let lanes = match op {
        Operand::A => mk.mr,
        Operand::B => mk.nr,
    };
    for panel in buf.chunks_exact_mut(k * lanes) {
        #[cfg(target_arch = "x86_64")]
        if mk.isa == Isa::Avx512 && is_x86_feature_detected!("avx512bw") {
            // SAFETY: AVX-512F and BW are present (the path's own check and the one above),
            // AVX512-BF16 where `has_cvt`; the panel holds k × lanes floats.
            unsafe { avx512::panel(panel, k, lanes, op.pad(), avx512::has_cvt()) };
            continue;
        }
        panel_scalar(panel, k, lanes, op.pad());
    }
}

/// The reference conversion of one panel.
fn panel_scalar(panel: &mut [f32], k: usize, lanes: usize, pad: u32) {
    for p in 0..k.div_ceil(2) {
        for l in 0..lanes {
            let hi = f32_to_bf16(panel[2 * p * lanes + l]) as u32;
            let lo = match panel.get((2 * p + 1) * lanes + l) {
                Some(&v) if 2 * p + 1 < k => f32_to_bf16(v) as u32,
                _ => pad,
            };
            // Step p is written after steps 2p and 2p + 1 were read (p ≤ 2p).
            panel[p * lanes + l] = f32::from_bits((hi << 16) | lo);
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512 {
    use core::arch::x86_64::*;

    /// [`super::f32_to_bf16`] on 16 lanes: nearest even; NaN quieted; denormals to signed 0.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(crate) fn round(u: __m512i) -> __m512i {
        let hi = _mm512_srli_epi32::<16>(u);
        let abs = _mm512_and_si512(u, _mm512_set1_epi32(0x7FFF_FFFF));
        let lsb = _mm512_and_si512(hi, _mm512_set1_epi32(1));
        let biased = _mm512_add_epi32(_mm512_add_epi32(u, _mm512_set1_epi32(0x7FFF)), lsb);
        let r = _mm512_srli_epi32::<16>(biased);
        let nan = _mm512_cmpgt_epu32_mask(abs, _mm512_set1_epi32(0x7F80_0000));
        let tiny = _mm512_cmplt_epu32_mask(abs, _mm512_set1_epi32(0x0080_0000));
        let r = _mm512_mask_mov_epi32(r, nan, _mm512_or_si512(hi, _mm512_set1_epi32(0x40)));
        _mm512_mask_mov_epi32(r, tiny, _mm512_and_si512(hi, _mm512_set1_epi32(0x8000)))
    }

    /// Whether `vcvtne2ps2bf16` (AVX512-BF16) may run here (read once).
    pub(crate) fn has_cvt() -> bool {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| is_x86_feature_detected!("avx512bf16"))
    }

    /// Word `i` of 16 pair words, its bf16 halves read from lanes `i` (low) and `16 + i`
    /// (high) of `vcvtne2ps2bf16`'s result.
    static INTERLEAVE: [u16; 32] = {
        let mut t = [0u16; 32];
        let mut i = 0;
        while i < 16 {
            t[2 * i] = i as u16;
            t[2 * i + 1] = 16 + i as u16;
            i += 1;
        }
        t
    };

    /// 16 pair words `round(hi) << 16 | round(lo)` from two vectors of f32 bits. With `cvt`
    /// ([`has_cvt`]) one `vcvtne2ps2bf16` rounds both, which is [`round`] to the bit (it reads
    /// denormals as zero and quiets NaNs just so), and a word shuffle interleaves them: a
    /// quarter of the instructions. The pair planes' rounding is mostly bound by memory: in
    /// one-thread bf16 inference at 128×171 (`perf`) it took 6.6 % of the samples against 7.9.
    ///
    /// # Safety
    /// With `cvt`, the CPU has AVX512-BF16 (pass [`has_cvt`]).
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(crate) unsafe fn join(hi: __m512i, lo: __m512i, cvt: bool) -> __m512i {
        if !cvt {
            return _mm512_or_si512(_mm512_slli_epi32::<16>(round(hi)), round(lo));
        }
        let both: __m512i;
        // SAFETY: the CPU has AVX512-BF16 (the contract); registers only. Lanes 0–15 of the
        // result are `lo` rounded, 16–31 `hi`.
        unsafe {
            core::arch::asm!(
                "vcvtne2ps2bf16 {r}, {a}, {b}",
                r = lateout(zmm_reg) both,
                a = in(zmm_reg) hi,
                b = in(zmm_reg) lo,
                options(pure, nomem, nostack, preserves_flags),
            );
        }
        // SAFETY: INTERLEAVE holds 64 bytes.
        let idx = unsafe { _mm512_loadu_si512(INTERLEAVE.as_ptr().cast()) };
        _mm512_permutexvar_epi16(idx, both)
    }

    /// The f32 bits that round to pad word `pad` (`+0` → 0, `−0` → 0x8000).
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn pad_bits(pad: u32) -> __m512i {
        _mm512_set1_epi32((pad << 16) as i32)
    }

    /// [`super::panel_scalar`] with 16 lanes per instruction, rounding by [`join`] (`cvt` as
    /// there).
    ///
    /// # Safety
    /// AVX-512F and BW must be available (and AVX512-BF16 with `cvt`); `panel.len() >= k *
    /// lanes`.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn panel(panel: &mut [f32], k: usize, lanes: usize, pad: u32, cvt: bool) {
        assert!(panel.len() >= k * lanes);
        let base = panel.as_mut_ptr() as *mut i32;
        let padv = pad_bits(pad);
        for p in 0..k.div_ceil(2) {
            for l0 in (0..lanes).step_by(16) {
                let m: __mmask16 = if lanes - l0 >= 16 {
                    0xFFFF
                } else {
                    (1u16 << (lanes - l0)) - 1
                };
                // SAFETY: lanes l0.. of steps 2p and 2p + 1 (< k) lie inside the panel; the
                // mask keeps every access inside its step. Both reads precede the store, and
                // step p ≤ 2p has been read already; `cvt` as this function's contract.
                unsafe {
                    let hi = _mm512_maskz_loadu_epi32(m, base.add(2 * p * lanes + l0));
                    let lo = if 2 * p + 1 < k {
                        _mm512_maskz_loadu_epi32(m, base.add((2 * p + 1) * lanes + l0))
                    } else {
                        padv
                    };
                    _mm512_mask_storeu_epi32(base.add(p * lanes + l0), m, join(hi, lo, cvt));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The SIMD conversion, by shifts and masks and (where the CPU has it) by
    /// `vcvtne2ps2bf16`, equals the scalar one on special and random bit patterns, odd and
    /// even K, 8 and 32 lanes.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn simd_conversion_matches_scalar() {
        if !(is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw")) {
            return;
        }
        let specials = [
            0u32,
            0x8000_0000,
            1,
            0x8000_0001,
            0x007F_FFFF,
            0x0080_0000,
            0x3F80_8000,
            0x3F81_8000,
            0x7F7F_FFFF,
            0xFF7F_FFFF,
            0x7F80_0000,
            0xFF80_0000,
            0x7F80_0001,
            0xFFC0_0001,
            0x7FFF_FFFF,
            0x3F80_7FFF,
        ];
        let mut s = 0x9E37_79B9_7F4A_7C15u64;
        for k in [1usize, 2, 3, 7, 64] {
            for lanes in [8usize, 32] {
                let v: Vec<f32> = (0..k * lanes)
                    .map(|i| {
                        s ^= s << 13;
                        s ^= s >> 7;
                        s ^= s << 17;
                        f32::from_bits(if i % 5 == 0 {
                            specials[i % specials.len()]
                        } else {
                            s as u32
                        })
                    })
                    .collect();
                for (pad, cvt) in [0, 0x8000]
                    .into_iter()
                    .flat_map(|p| [(p, false), (p, true)])
                    .filter(|&(_, cvt)| !cvt || avx512::has_cvt())
                {
                    let (mut v, mut w) = (v.clone(), v.clone());
                    panel_scalar(&mut v, k, lanes, pad);
                    // SAFETY: checked features (AVX512-BF16 with `cvt`); w holds k × lanes
                    // floats.
                    unsafe { avx512::panel(&mut w, k, lanes, pad, cvt) };
                    let (a, b): (Vec<u32>, Vec<u32>) = (
                        v.iter().map(|x| x.to_bits()).collect(),
                        w.iter().map(|x| x.to_bits()).collect(),
                    );
                    assert_eq!(a, b, "k {k}, {lanes} lanes, pad {pad:#x}, cvt {cvt}");
                }
            }
        }
    }
}
