//! Reproducible test and benchmark data: one xorshift32 generator for the benches, the Miri
//! test and the unit tests, so that their inputs are defined in one place. Not part of the
//! kernels' API.

/// The xorshift32 stream (shifts 13, 17, 5) from `state` (a zero state stays zero).
pub fn xorshift32(mut state: u32) -> impl Iterator<Item = u32> {
    std::iter::repeat_with(move || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        state
    })
}

/// `len` values in [-0.5, 0.5) from `seed`.
pub fn fill(len: usize, seed: u32) -> Vec<f32> {
    xorshift32(seed.wrapping_mul(2654435761) | 1)
        .take(len)
        .map(|s| (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5)
        .collect()
}

/// ResNet34's 3×3 stride-1 layers, one per stage, as (channels, height, width) of their input
/// at a 128×171 image (the benches' default) ...
pub const RESNET34_3X3_128X171: [(usize, usize, usize); 4] =
    [(64, 32, 43), (128, 16, 22), (256, 8, 11), (512, 4, 6)];
/// ... and at a 64×85 image.
pub const RESNET34_3X3_64X85: [(usize, usize, usize); 4] =
    [(64, 16, 22), (128, 8, 11), (256, 4, 6), (512, 2, 3)];

/// The inputs of a convolution's three passes, `[x, w, dy]` (seeds 3, 4 and 5), as the
/// benches time them.
pub fn conv_inputs(g: &crate::geom::Conv2dGeom) -> [Vec<f32>; 3] {
    [fill(g.x_len(), 3), fill(g.w_len(), 4), fill(g.y_len(), 5)]
}

/// The geometry of a 3×3, stride-1 convolution (Winograd's kind) with padding `(ph, pw)`.
pub fn conv3x3(
    n: usize,
    c_in: usize,
    (h, w): (usize, usize),
    c_out: usize,
    (ph, pw): (usize, usize),
) -> crate::geom::Conv2dGeom {
    crate::geom::Conv2dGeom {
        n,
        c_in,
        h,
        w,
        c_out,
        kh: 3,
        kw: 3,
        sh: 1,
        sw: 1,
        ph,
        pw,
    }
}

/// The geometry of a convolution with a square `k × k` kernel, stride `s` and padding `p` in
/// both directions.
pub fn conv_square(
    n: usize,
    c_in: usize,
    (h, w): (usize, usize),
    c_out: usize,
    (k, s, p): (usize, usize, usize),
) -> crate::geom::Conv2dGeom {
    crate::geom::Conv2dGeom {
        kh: k,
        kw: k,
        sh: s,
        sw: s,
        ..conv3x3(n, c_in, (h, w), c_out, (p, p))
    }
}

/// The output rows of the bf16 by-pixels tile that holds output pixel `(oy, ox)` of `g`, as
/// the tests' reference sums define it: tiles of 6 within an output row where that wastes at
/// most 15 % of their rows, else the 6 pixels from the multiple of 6 below, across rows. The
/// tile runs the kernel rows that read the input for one of these rows.
pub fn pixel_tile_rows(g: &crate::geom::Conv2dGeom, oy: usize, ox: usize) -> Vec<usize> {
    let (oh, ow) = (g.out_h(), g.out_w());
    if ow.div_ceil(6) * 6 * 100 <= ow * 115 {
        vec![oy]
    } else {
        let first = (oy * ow + ox) / 6 * 6;
        (first..(first + 6).min(oh * ow)).map(|q| q / ow).collect()
    }
}
