//! JFIF YCbCr (full-range BT.601) → RGB in libjpeg's fixed point: 16 fractional bits, the
//! constants rounded as its `FIX()`, the red and blue terms rounded, green's sum rounded once.

const FIX_1_402: i32 = 91881;
const FIX_1_772: i32 = 116130;
const FIX_0_71414: i32 = 46802;
const FIX_0_34414: i32 = 22554;
const HALF: i32 = 1 << 15;

crate::simd::simd_fn!(
    /// One row: `y`, `cb`, `cr` → interleaved RGB in `out` (3 bytes per sample).
    fn ycc_row(y: &[u8], cb: &[u8], cr: &[u8], out: &mut [u8]) -> () => ycc_row_body
);

pub(crate) fn ycc_to_rgb_row(y: &[u8], cb: &[u8], cr: &[u8], out: &mut [u8]) {
    ycc_row(y, cb, cr, out)
}

#[inline(always)]
fn ycc_row_body(y: &[u8], cb: &[u8], cr: &[u8], out: &mut [u8]) {
    for (((o, &y), &cb), &cr) in out.chunks_exact_mut(3).zip(y).zip(cb).zip(cr) {
        let (y, cb, cr) = (y as i32, cb as i32 - 128, cr as i32 - 128);
        let r = y + ((FIX_1_402 * cr + HALF) >> 16);
        let g = y + ((-FIX_0_34414 * cb - FIX_0_71414 * cr + HALF) >> 16);
        let b = y + ((FIX_1_772 * cb + HALF) >> 16);
        o[0] = r.clamp(0, 255) as u8;
        o[1] = g.clamp(0, 255) as u8;
        o[2] = b.clamp(0, 255) as u8;
    }
}

/// One grey row → RGB.
pub(crate) fn grey_to_rgb_row(y: &[u8], out: &mut [u8]) {
    for (o, &v) in out.chunks_exact_mut(3).zip(y) {
        o.fill(v);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neutral_and_primaries() {
        let mut out = [0u8; 9];
        ycc_to_rgb_row(&[0, 128, 255], &[128; 3], &[128; 3], &mut out);
        assert_eq!(out, [0, 0, 0, 128, 128, 128, 255, 255, 255]);
        // Pure red in JFIF: Y 76, Cb 85, Cr 255 (libjpeg's forward transform).
        ycc_to_rgb_row(&[76], &[85], &[255], &mut out[..3]);
        assert_eq!(&out[..3], &[254, 0, 0]);
    }
}
