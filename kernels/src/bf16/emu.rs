//! The scalar semantics both paths share: `vcvtneps2bf16` and one lane of `vdpbf16ps`.

/// bf16 → f32: exact (bf16 is the high half of an f32).
#[inline]
pub fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// f32 → bf16 exactly as `vcvtneps2bf16`: round to nearest even; a NaN stays NaN, quieted,
/// sign and high payload kept; a denormal input becomes a zero of its sign (the instruction
/// reads denormals as zero regardless of MXCSR). A normal f32 cannot round to a bf16
/// denormal (same exponent range), so no output flush arises.
#[inline]
pub fn f32_to_bf16(x: f32) -> u16 {
    let u = x.to_bits();
    if x.is_nan() {
        return ((u >> 16) as u16) | 0x0040;
    }
    if x.is_subnormal() {
        return ((u >> 16) & 0x8000) as u16;
    }
    // Adding 0x7FFF plus the kept lsb rounds half to even; no overflow: u ≤ 0xFF80_0000 here.
    ((u + 0x7FFF + ((u >> 16) & 1)) >> 16) as u16
}

/// [`f32_to_bf16`] over a slice.
pub fn f32_slice_to_bf16(src: &[f32], dst: &mut [u16]) {
    assert_eq!(src.len(), dst.len(), "f32_slice_to_bf16: length mismatch");
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = f32_to_bf16(s);
    }
}

/// [`bf16_to_f32`] over a slice.
pub fn bf16_slice_to_f32(src: &[u16], dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len(), "bf16_slice_to_f32: length mismatch");
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = bf16_to_f32(s);
    }
}

/// A zero of `x`'s sign if `x` is denormal, else `x`: the instruction's DAZ and FTZ.
#[inline]
fn flush(x: f32) -> f32 {
    if x.is_subnormal() {
        f32::from_bits(x.to_bits() & 0x8000_0000)
    } else {
        x
    }
}

/// One step of `vdpbf16ps` on one lane: `acc + a·b` fused (one rounding, to nearest even),
/// denormal operands read as zero, and a result flushed to a zero of its sign when it is
/// tiny, which x86 decides after rounding (to 24 bits with unbounded exponent: see
/// `tiny_after_rounding`). A NaN result is `a` quieted if `a` is NaN, else `b`, else
/// `acc`; an invalid operation (∞·0, ∞ − ∞) gives the x86 default NaN `0xFFC0_0000`.
#[inline]
pub fn dp_step(acc: f32, a: u16, b: u16) -> f32 {
    let (fa, fb, fc) = (flush(bf16_to_f32(a)), flush(bf16_to_f32(b)), flush(acc));
    let r = fa.mul_add(fb, fc);
    if r.is_nan() {
        return nan_result(fa, fb, fc);
    }
    if r.abs() <= f32::MIN_POSITIVE && r != 0.0 && tiny_after_rounding(fa, fb, fc) {
        return f32::from_bits(r.to_bits() & 0x8000_0000);
    }
    r
}

/// The NaN `vdpbf16ps` returns (priority: `a`, `b`, `acc`, then the default NaN).
#[cold]
fn nan_result(fa: f32, fb: f32, fc: f32) -> f32 {
    let quiet = |x: f32| f32::from_bits(x.to_bits() | 0x0040_0000);
    match [fa, fb, fc].into_iter().find(|x| x.is_nan()) {
        Some(x) => quiet(x),
        None => f32::from_bits(0xFFC0_0000),
    }
}

/// Whether the exact `fa·fb + fc` (its rounded value `r` has `|r| ≤ 2^-126`) rounds, to 24
/// bits with unbounded exponent, below 2^-126 in magnitude: x86's tininess after rounding,
/// which `vdpbf16ps` flushes. It differs from `|r| < 2^-126` only on exact values in
/// `[2^-126 − 2^-150, 2^-126 − 2^-151)`, which round to 2^-126 with gradual underflow.
#[cold]
fn tiny_after_rounding(fa: f32, fb: f32, fc: f32) -> bool {
    // The product of two bf16 is exact in f64, and a two-sum gives the exact x = s + err.
    let (p, c) = (fa as f64 * fb as f64, fc as f64);
    let s = c + p;
    let bb = s - c;
    let err = (c - (s - bb)) + (p - bb);
    // Values at or above the midpoint T round to 2^-126 (the tie goes to its even mantissa).
    let t = f64::from(f32::MIN_POSITIVE) - 2f64.powi(-151);
    let (s_abs, err_out) = (s.abs(), if s < 0.0 { -err } else { err });
    !(s_abs > t || (s_abs == t && err_out >= 0.0))
}

/// One whole `vdpbf16ps` lane on 32-bit pairs (bf16 `2i` low, `2i + 1` high): high first.
#[inline]
pub fn dp_pair(acc: f32, a: u32, b: u32) -> f32 {
    let acc = dp_step(acc, (a >> 16) as u16, (b >> 16) as u16);
    dp_step(acc, a as u16, b as u16)
}
