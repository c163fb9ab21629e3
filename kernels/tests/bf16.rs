//! The bf16 GEMM: conversions against a reference written another way, the step emulation
//! against the real `vdpbf16ps` / `vcvtneps2bf16` on this CPU, the portable GEMM against a
//! naive loop to the bit, the AVX512-BF16 GEMM against the portable one to the bit, and the
//! error against an f64 GEMM within the recursive-summation bound.

mod common;

use common::Rng;
use lieposenet_kernels::bf16::*;

/// The real instructions, one 512-bit vector at a time.
#[cfg(target_arch = "x86_64")]
mod hw {
    use core::arch::x86_64::*;

    pub fn available() -> bool {
        lieposenet_kernels::bf16::Bf16Path::Avx512Bf16.supported()
    }

    /// `vdpbf16ps acc, a, b` on 16 lanes of bf16 pairs.
    pub fn dp(acc: [f32; 16], a: [u32; 16], b: [u32; 16]) -> [f32; 16] {
        assert!(available());
        // SAFETY: the CPU has AVX-512F and AVX512-BF16 (asserted above).
        unsafe { dp_raw(acc, a, b) }
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    fn dp_raw(acc: [f32; 16], a: [u32; 16], b: [u32; 16]) -> [f32; 16] {
        // SAFETY: all three are plain 512-bit values; transmute only changes the type.
        unsafe {
            let r = _mm512_dpbf16_ps(
                core::mem::transmute::<[f32; 16], __m512>(acc),
                core::mem::transmute::<[u32; 16], __m512bh>(a),
                core::mem::transmute::<[u32; 16], __m512bh>(b),
            );
            core::mem::transmute::<__m512, [f32; 16]>(r)
        }
    }

    /// `vcvtneps2bf16` on 16 floats.
    pub fn cvt(x: [f32; 16]) -> [u16; 16] {
        assert!(available());
        // SAFETY: as in `dp`.
        unsafe { cvt_raw(x) }
    }

    #[target_feature(enable = "avx512f,avx512bf16")]
    fn cvt_raw(x: [f32; 16]) -> [u16; 16] {
        // SAFETY: plain 512- and 256-bit values.
        unsafe {
            let r = _mm512_cvtneps_pbh(core::mem::transmute::<[f32; 16], __m512>(x));
            core::mem::transmute::<__m256bh, [u16; 16]>(r)
        }
    }
}

/// f32 → bf16 by a different route: the two bf16 neighbours toward and away from zero,
/// compared in f64 (exact here), ties to the even one; NaN and denormals by their rules.
fn ref_to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let sign = (bits >> 31) as u16;
    if x.is_nan() {
        return ((bits | 0x0040_0000) >> 16) as u16;
    }
    if (bits >> 23) & 0xFF == 0 {
        return sign << 15; // zero or denormal (read as zero)
    }
    let down = bits & 0xFFFF_0000;
    let lo = f32::from_bits(down).abs() as f64;
    // The next bf16 up in magnitude; past the largest finite it is 2^128 (rounds to inf).
    let hi = if down & 0x7FFF_FFFF == 0x7F7F_0000 {
        2f64.powi(128)
    } else {
        f32::from_bits(down + 0x1_0000).abs() as f64
    };
    let v = (x.abs() as f64, (down >> 16) as u16);
    let (dl, dh) = (v.0 - lo, hi - v.0);
    if dl < dh || (dl == dh && v.1 & 1 == 0) || x.is_infinite() {
        v.1
    } else {
        v.1 + 1
    }
}

/// bf16 → f32 from its fields, in f64.
fn ref_to_f32(h: u16) -> f32 {
    let (s, e, f) = (
        (h >> 15) as i32,
        ((h >> 7) & 0xFF) as i32,
        (h & 0x7F) as f64,
    );
    let mag = match e {
        0 => f * 2f64.powi(-133),
        255 if f == 0.0 => f64::INFINITY,
        255 => f64::NAN,
        _ => (128.0 + f) * 2f64.powi(e - 134),
    };
    let v = if s == 1 { -mag } else { mag } as f32;
    if e == 255 && f != 0.0 {
        f32::from_bits((h as u32) << 16) // NaN payloads are not values
    } else {
        v
    }
}

#[test]
fn every_bf16_converts_and_round_trips() {
    for h in 0..=u16::MAX {
        let x = bf16_to_f32(h);
        assert_eq!(
            x.to_bits(),
            ref_to_f32(h).to_bits(),
            "bf16_to_f32({h:#06x})"
        );
        let back = f32_to_bf16(x);
        let want = if x.is_nan() {
            h | 0x40
        } else if x.is_subnormal() {
            h & 0x8000
        } else {
            h
        };
        assert_eq!(back, want, "round trip of {h:#06x}");
        assert_eq!(back, ref_to_bf16(x), "reference on {h:#06x}");
    }
}

fn special_f32() -> Vec<f32> {
    let bits: [u32; 22] = [
        0x0000_0000,
        0x8000_0000,
        0x0000_0001,
        0x8000_0001,
        0x007F_FFFF,
        0x807F_FFFF,
        0x0080_0000,
        0x0080_8000,
        0x0081_8000,
        0x3F80_8000,
        0x3F81_8000,
        0x3F80_8001,
        0x7F7F_7FFF,
        0x7F7F_8000,
        0x7F7F_FFFF,
        0xFF7F_8000,
        0x7F80_0000,
        0xFF80_0000,
        0x7F80_0001,
        0xFF80_0001,
        0x7FC0_0000,
        0xFFFF_FFFF,
    ];
    bits.iter().map(|&b| f32::from_bits(b)).collect()
}

#[test]
fn special_and_random_f32_convert_like_the_reference_and_the_instruction() {
    let mut xs = special_f32();
    let mut rng = Rng::new(1);
    xs.extend((0..4_000_000).map(|_| f32::from_bits(rng.next_u64() as u32)));
    // Halfway cases and denormals are rare in random bits: add them on purpose.
    xs.extend((0..200_000).map(|_| f32::from_bits(((rng.next_u64() as u32) & !0xFFFF) | 0x8000)));
    xs.extend((0..200_000).map(|_| f32::from_bits((rng.next_u64() as u32) & 0x807F_FFFF)));
    for &x in &xs {
        assert_eq!(
            f32_to_bf16(x),
            ref_to_bf16(x),
            "f32_to_bf16({:#010x})",
            x.to_bits()
        );
    }
    let mut out = vec![0u16; xs.len()];
    f32_slice_to_bf16(&xs, &mut out);
    assert!(out.iter().zip(&xs).all(|(&o, &x)| o == f32_to_bf16(x)));
    let mut back = vec![0f32; xs.len()];
    bf16_slice_to_f32(&out, &mut back);
    assert!(back
        .iter()
        .zip(&out)
        .all(|(b, &o)| b.to_bits() == bf16_to_f32(o).to_bits()));
    #[cfg(target_arch = "x86_64")]
    if hw::available() {
        for chunk in xs.chunks_exact(16) {
            let got = hw::cvt(chunk.try_into().unwrap());
            for (g, &x) in got.iter().zip(chunk) {
                assert_eq!(*g, f32_to_bf16(x), "vcvtneps2bf16({:#010x})", x.to_bits());
            }
        }
        println!(
            "checked {} conversions against vcvtneps2bf16",
            xs.len() / 16 * 16
        );
    }
}

/// A bf16 with an exponent drawn near the interesting places: zero and denormals, the
/// bottom of the normal range, where products land near 2^-126, around 1, the top, inf/NaN.
fn wild_bf16(rng: &mut Rng) -> u16 {
    let r = rng.next_u64();
    let exps: [u16; 12] = [0, 0, 1, 2, 60, 63, 64, 66, 127, 128, 254, 255];
    let e = match r % 16 {
        i @ 0..=11 => exps[i as usize],
        12 => 127 + (r >> 8) as u16 % 8,
        _ => ((r >> 8) as u16 % 32) + 48,
    };
    let e = if e == 255 && !(r >> 20).is_multiple_of(4) {
        254
    } else {
        e
    };
    ((r >> 32) as u16 & 0x8000) | (e << 7) | ((r >> 40) as u16 & 0x7F)
}

/// An f32 accumulator drawn the same way.
fn wild_f32(rng: &mut Rng) -> f32 {
    let r = rng.next_u64();
    let exps: [u32; 10] = [0, 0, 1, 2, 3, 127, 128, 130, 254, 255];
    let e = match r % 14 {
        i @ 0..=9 => exps[i as usize],
        10 => 1,
        _ => (r >> 8) as u32 % 254 + 1,
    };
    let e = if e == 255 && !(r >> 20).is_multiple_of(4) {
        254
    } else {
        e
    };
    let mant = (r >> 32) as u32 & 0x7F_FFFF;
    let mant = if (r >> 16).is_multiple_of(4) {
        mant & 0x7F_0000
    } else {
        mant
    };
    f32::from_bits(((r >> 63) as u32) << 31 | e << 23 | mant)
}

/// Same bits, or both NaN of the same sign.
fn same(x: f32, y: f32) -> bool {
    x.to_bits() == y.to_bits()
}

/// The probe the whole emulation rests on: `dp_pair` against the real `vdpbf16ps`.
#[test]
#[cfg(target_arch = "x86_64")]
fn dp_pair_matches_vdpbf16ps() {
    if !hw::available() {
        println!("no AVX512-BF16 on this CPU: probe skipped");
        return;
    }
    let mut rng = Rng::new(7);
    let mut cases: Vec<(f32, u32, u32)> = Vec::new();
    let pair = |h: u16, l: u16| ((h as u32) << 16) | l as u32;
    // Order: 1·(−1) + 2^-30·1 from 1 is 2^-30 high first, 0 low first.
    let one = f32_to_bf16(1.0);
    cases.push((
        1.0,
        pair(f32_to_bf16(-1.0), f32_to_bf16(2f32.powi(-30))),
        pair(one, one),
    ));
    cases.push((
        1.0,
        pair(f32_to_bf16(2f32.powi(-30)), f32_to_bf16(-1.0)),
        pair(one, one),
    ));
    // Tininess: exact sums just under 2^-126 (see the module docs of the test at the end).
    let (t76, t75) = (
        f32_to_bf16(2f32.powi(-76)),
        f32_to_bf16(-(2f32.powi(-75)) * 1.0078125),
    );
    let tiny = f32_to_bf16(2f32.powi(-100));
    let m_tiny = f32_to_bf16(-(2f32.powi(-100)));
    cases.push((f32::MIN_POSITIVE, pair(t76, 0), pair(t75, 0)));
    cases.push((f32::MIN_POSITIVE, pair(tiny, 0), pair(m_tiny, 0)));
    for _ in 0..2_000_000 {
        let (a, b) = (
            pair(wild_bf16(&mut rng), wild_bf16(&mut rng)),
            pair(wild_bf16(&mut rng), wild_bf16(&mut rng)),
        );
        cases.push((wild_f32(&mut rng), a, b));
    }
    let mut bad = 0;
    for ch in cases.chunks(16) {
        let mut acc = [0f32; 16];
        let (mut a, mut b) = ([0u32; 16], [0u32; 16]);
        for (i, &(c, x, y)) in ch.iter().enumerate() {
            (acc[i], a[i], b[i]) = (c, x, y);
        }
        let got = hw::dp(acc, a, b);
        for i in 0..ch.len() {
            let want = dp_pair(acc[i], a[i], b[i]);
            if !same(got[i], want) {
                bad += 1;
                if bad < 20 {
                    println!(
                        "acc {:#010x} a {:#010x} b {:#010x}: hw {:#010x} emu {:#010x}",
                        acc[i].to_bits(),
                        a[i],
                        b[i],
                        got[i].to_bits(),
                        want.to_bits()
                    );
                }
            }
        }
    }
    assert_eq!(
        bad,
        0,
        "{bad} of {} lanes differ from vdpbf16ps",
        cases.len()
    );
}

#[test]
fn dp_step_flushes_tiny_results_after_rounding() {
    // Exact 2^-126 − 2^-151 − 2^-158: rounds to 2^-126 with gradual underflow but below it
    // with unbounded exponent, so x86 (tininess after rounding) flushes it.
    let (a, b) = (
        f32_to_bf16(2f32.powi(-76)),
        f32_to_bf16(-(2f32.powi(-75)) * 1.0078125),
    );
    assert_eq!(dp_step(f32::MIN_POSITIVE, a, b).to_bits(), 0);
    // Exact 2^-126 − 2^-200 rounds to 2^-126 either way: kept.
    let (a, b) = (
        f32_to_bf16(2f32.powi(-100)),
        f32_to_bf16(-(2f32.powi(-100))),
    );
    assert_eq!(dp_step(f32::MIN_POSITIVE, a, b), f32::MIN_POSITIVE);
    // A negative tiny result is −0; a denormal accumulator is read as zero.
    let (a, b) = (f32_to_bf16(-(2f32.powi(-70))), f32_to_bf16(2f32.powi(-70)));
    assert_eq!(dp_step(0.0, a, b).to_bits(), 0x8000_0000);
    assert_eq!(dp_step(f32::from_bits(1), 0, 0).to_bits(), 0);
}

/// The naive reference: a triple loop over K in order, one fused step per product, with
/// its own DAZ/FTZ (no padding: an odd K must come out the same).
fn naive(m: usize, n: usize, k: usize, a: &[u16], b: &[u16], c: &mut [f32], acc: bool) {
    for i in 0..m {
        for j in 0..n {
            let mut s = if acc { c[i * n + j] } else { 0.0 };
            for p in 0..k {
                s = dp_step(s, a[i * k + p], b[p * n + j]);
            }
            c[i * n + j] = s;
        }
    }
}

/// Uniform in [-1, 1), or `wild_bf16` (denormals, underflowing products, ∞, NaN): the
/// hardware path must keep NaN priority (A before B) and every flush.
fn rand_bf16(rng: &mut Rng, len: usize, wild: bool) -> Vec<u16> {
    (0..len)
        .map(|_| {
            if wild {
                wild_bf16(rng)
            } else {
                f32_to_bf16(rng.unit())
            }
        })
        .collect()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn check_shape(path: Bf16Path, m: usize, n: usize, k: usize, seed: u64, wild: bool) {
    let mut rng = Rng::new(seed);
    let (a, b) = (
        rand_bf16(&mut rng, m * k, wild),
        rand_bf16(&mut rng, k * n, wild),
    );
    let c0: Vec<f32> = (0..m * n).map(|_| rng.unit()).collect();
    for acc in [false, true] {
        let (mut want, mut got) = (c0.clone(), c0.clone());
        match path {
            Bf16Path::Portable => naive(m, n, k, &a, &b, &mut want, acc),
            _ => gemm_bf16_on(Bf16Path::Portable, m, n, k, &a, &b, &mut want, acc),
        }
        gemm_bf16_on(path, m, n, k, &a, &b, &mut got, acc);
        assert!(
            bits(&got) == bits(&want),
            "{} m={m} n={n} k={k} acc={acc} wild={wild}",
            path.name()
        );
    }
}

#[test]
fn portable_gemm_equals_the_naive_loop_to_the_bit() {
    let mut rng = Rng::new(3);
    let mut shapes = vec![
        (1, 1, 1),
        (1, 1, 2),
        (1, 33, 3),
        (9, 1, 5),
        (8, 32, 7),
        (17, 65, 1),
        (0, 3, 4),
        (3, 0, 4),
        (3, 4, 0),
    ];
    for _ in 0..60 {
        let r = rng.next_u64();
        shapes.push((
            1 + r as usize % 40,
            1 + (r >> 8) as usize % 80,
            1 + (r >> 16) as usize % 40,
        ));
    }
    for (s, &(m, n, k)) in shapes.iter().enumerate() {
        check_shape(Bf16Path::Portable, m, n, k, s as u64, s % 3 == 0);
    }
}

#[test]
fn odd_k_padding_keeps_a_negative_zero() {
    // (−2^-70)·2^-70 is tiny, flushed to −0; the pad step must not turn it into +0.
    let (a, b) = (
        [f32_to_bf16(-(2f32.powi(-70)))],
        [f32_to_bf16(2f32.powi(-70))],
    );
    for path in [Bf16Path::Portable, Bf16Path::Avx512Bf16] {
        if path.supported() {
            let mut c = [1.0f32];
            gemm_bf16_on(path, 1, 1, 1, &a, &b, &mut c, false);
            assert_eq!(c[0].to_bits(), 0x8000_0000, "{}", path.name());
        }
    }
}

#[test]
fn avx512bf16_gemm_equals_portable_to_the_bit() {
    println!("bf16 path in use: {}", bf16_path().name());
    if !Bf16Path::Avx512Bf16.supported() {
        println!("no AVX512-BF16 on this CPU: only the portable path is tested");
        return;
    }
    // ResNet34's conv GEMMs (M = output channels, K = Cin·kh·kw, N = output pixels at
    // 224², scaled down), the 7×7 stem's odd K, 1×1 downsamples, and edge tiles.
    let shapes = [
        (64, 392, 147),
        (64, 392, 576),
        (128, 196, 1152),
        (128, 98, 64),
        (256, 49, 2304),
        (256, 49, 128),
        (512, 49, 4608),
        (512, 25, 256),
        (13, 37, 5),
        (1, 1, 1),
        (9, 33, 3),
    ];
    for (s, &(m, n, k)) in shapes.iter().enumerate() {
        check_shape(Bf16Path::Avx512Bf16, m, n, k, 100 + s as u64, false);
        check_shape(
            Bf16Path::Avx512Bf16,
            m.min(40),
            n.min(70),
            k.min(300),
            200 + s as u64,
            true,
        );
    }
}

/// Against f64: each of the K − 1 additions after the first exact product rounds once (the
/// products of two bf16 are exact in f32 here), so |ĉ − c| ≤ γ_{K−1} Σ|a||b| with
/// γ_n = n u / (1 − n u), u = 2^-24 (Higham, recursive summation).
#[test]
fn bf16_gemm_error_is_within_the_summation_bound() {
    let (m, n, k) = (24, 70, 1153);
    let mut rng = Rng::new(11);
    let (a, b) = (
        rand_bf16(&mut rng, m * k, false),
        rand_bf16(&mut rng, k * n, false),
    );
    let mut c = vec![0f32; m * n];
    gemm_bf16(m, n, k, &a, &b, &mut c, false);
    let u = 2f64.powi(-24);
    let g = (k - 1) as f64 * u / (1.0 - (k - 1) as f64 * u);
    let mut worst = 0f64;
    for i in 0..m {
        for j in 0..n {
            let (mut exact, mut mag) = (0f64, 0f64);
            for p in 0..k {
                let t = bf16_to_f32(a[i * k + p]) as f64 * bf16_to_f32(b[p * n + j]) as f64;
                exact += t;
                mag += t.abs();
            }
            let err = (c[i * n + j] as f64 - exact).abs();
            assert!(
                err <= g * mag * (1.0 + 1e-9),
                "C[{i}][{j}]: error {err:e} over {:e}",
                g * mag
            );
            worst = worst.max(err / (u * mag));
        }
    }
    println!("worst error {worst:.2} u·Σ|ab| (bound {:.0})", g / u);
}
