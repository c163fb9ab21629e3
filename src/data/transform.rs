//! Image transforms matching the reference pipeline
//! `Resize(256) → [ColorJitter] → ToTensor → Normalize(ImageNet)` on PIL images.
//!
//! The resize is a re-implementation of Pillow's antialiased bilinear resampling for 8-bit images
//! (triangle filter widened by the scale factor when shrinking, separable, horizontal pass first,
//! 22-bit fixed-point weights, rounding to `u8` after each pass), which is what torchvision's
//! `Resize` runs on a PIL image. The tests compare it against Pillow's own output.

use std::path::Path;

use image::RgbImage;
use rand::{Rng, SeedableRng};

use super::error::DataError;

/// ImageNet channel means (RGB), as in torchvision.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Random colour changes in the manner of torchvision's `ColorJitter`: each factor is drawn
/// uniformly from `[max(0, 1 − x), 1 + x]` (hue: a shift in `[−hue, hue]` turns), and the four
/// operations are applied in a random order.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColorJitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
}

impl Default for ColorJitter {
    /// The reference configuration: 0.2 each, no hue.
    fn default() -> Self {
        ColorJitter {
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            hue: 0.0,
        }
    }
}

/// What happens between the decoded file and the network input.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransformConfig {
    /// Resize so the shorter side has this many pixels (torchvision `Resize(int)`); `None` keeps
    /// the decoded size.
    pub resize: Option<usize>,
    /// Off (`None`) by default, as in the paper's runs.
    pub jitter: Option<ColorJitter>,
    /// Seeds the jitter; the draw for a sample depends on (seed, epoch, sample index) only.
    pub seed: u64,
    /// Decode a JPEG that is at least twice the resize target straight at 1/2, 1/4 or 1/8 of
    /// its size (each pixel the mean of the pixels it covers; `data::jpeg`), then resize that:
    /// several times faster, within a few 8-bit levels of the full decode + resize (see
    /// docs/benchmarks.md). Off: the full decode, exactly as Pillow + torchvision. The loader,
    /// `load_tensor` and `predict` read it; `LIEPOSENET_JPEG_FULL_DECODE=1` turns scaling off
    /// everywhere.
    pub dct_scaling: bool,
}

impl Default for TransformConfig {
    fn default() -> Self {
        TransformConfig {
            resize: Some(256),
            jitter: None,
            seed: 0,
            dct_scaling: true,
        }
    }
}

/// Decodes a PNG or JPEG file to 8-bit RGB (grey and alpha images are converted).
pub fn decode_image(path: &Path) -> Result<RgbImage, DataError> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, "cannot read image", &e))?;
    decode_image_bytes(&bytes, path)
}

/// Decodes an in-memory PNG or JPEG; `path` is only used in the error message.
pub fn decode_image_bytes(bytes: &[u8], path: &Path) -> Result<RgbImage, DataError> {
    let fmt = image::guess_format(bytes)
        .map_err(|_| DataError::new(path, "not a PNG or JPEG file (unrecognised header)"))?;
    // A header may claim any size: the decoder's own limits (ours, not the crate default)
    // refuse what no camera frame is before allocating its pixels.
    let reader = |limits: image::Limits| {
        let mut r = image::ImageReader::with_format(std::io::Cursor::new(bytes), fmt);
        r.limits(limits);
        r
    };
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_FRAME_SIDE);
    limits.max_image_height = Some(MAX_FRAME_SIDE);
    limits.max_alloc = Some(MAX_FRAME_BYTES);
    // The decoders are third-party code: one (zune-jpeg 0.5's AVX2 IDCT) panics on some corrupt
    // JPEGs (found by fuzzing, kept in fuzz/regressions/image_resize). A corrupt frame must be an
    // error naming the file, not a crash of the whole run.
    let decoded = std::panic::catch_unwind(|| reader(limits).decode()).map_err(|_| {
        DataError::new(
            path,
            format!("cannot decode {fmt:?} image: the decoder failed on corrupt data"),
        )
    })?;
    let img = decoded.map_err(|e| match e {
        // Only on refusal is the header read again, without limits, to name the size.
        image::ImageError::Limits(_) => {
            match reader(image::Limits::no_limits()).into_dimensions() {
                Ok((w, h)) => DataError::new(
                    path,
                    format!(
                        "the {fmt:?} header claims {w}×{h} pixels; frames may be at most \
                     {MAX_FRAME_SIDE} pixels a side and {} MiB decoded",
                        MAX_FRAME_BYTES >> 20
                    ),
                ),
                Err(_) => DataError::new(path, format!("cannot decode {fmt:?} image: {e}")),
            }
        }
        e => DataError::new(path, format!("cannot decode {fmt:?} image: {e}")),
    })?;
    Ok(img.into_rgb8())
}

pub use super::limits::{MAX_FRAME_BYTES, MAX_FRAME_SIDE};

/// Output `(width, height)` of torchvision's `Resize(size)`: the shorter side becomes `size`, the
/// longer `int(size · long / short)` (truncated), so 640×480 → 341×256.
pub fn resized_size(w: usize, h: usize, size: usize) -> (usize, usize) {
    assert!(w > 0 && h > 0 && size > 0, "resized_size of an empty image");
    if w <= h {
        (size, (size as u128 * h as u128 / w as u128) as usize)
    } else {
        ((size as u128 * w as u128 / h as u128) as usize, size)
    }
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Pillow's per-output-pixel filter taps for one axis: `(first input index, weights)`.
fn pil_coeffs(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filterscale; // the triangle filter has support 1
    let ss = 1.0 / filterscale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // Pillow rounds with a C cast (truncation towards zero) of `v + 0.5`.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let mut w: Vec<f64> = (xmin..xmax)
                .map(|x| {
                    let d = ((x as f64 - center + 0.5) * ss).abs();
                    if d < 1.0 {
                        1.0 - d
                    } else {
                        0.0
                    }
                })
                .collect();
            let sum: f64 = w.iter().sum();
            if sum != 0.0 {
                for v in w.iter_mut() {
                    *v /= sum;
                }
            }
            let one = (1u32 << PRECISION_BITS) as f64;
            let k = w
                .iter()
                .map(|&v| {
                    if v < 0.0 {
                        (-0.5 + v * one) as i32
                    } else {
                        (0.5 + v * one) as i32
                    }
                })
                .collect();
            (xmin, k)
        })
        .collect()
}

#[inline]
fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// One axis's taps padded to a common count `ksize`: `(first input index per output, ksize,
/// weights)`, `ksize` weights per output. A window that would run past the end starts earlier
/// instead, with zero weights in front: zero terms leave Pillow's integer sums unchanged, and
/// every window is one slice, so the passes need no per-tap bounds checks.
fn flat_coeffs(in_size: usize, out_size: usize) -> (Vec<usize>, usize, Vec<i32>) {
    let c = pil_coeffs(in_size, out_size);
    let ksize = c.iter().map(|(_, k)| k.len()).max().unwrap_or(0).max(1);
    let mut starts = Vec::with_capacity(out_size);
    let mut w = vec![0i32; out_size * ksize];
    for ((xmin, k), row) in c.iter().zip(w.chunks_exact_mut(ksize)) {
        // Each window lies inside the input, so ksize ≤ in_size.
        let start = (*xmin).min(in_size - ksize);
        row[xmin - start..xmin - start + k.len()].copy_from_slice(k);
        starts.push(start);
    }
    (starts, ksize, w)
}

crate::simd::simd_fn!(
    /// The horizontal pass over rows of `in_w` RGB pixels into rows of `out_w`.
    fn resize_rows(src: &[u8], in_w: usize, out_w: usize, cx: &(Vec<usize>, usize, Vec<i32>), tmp: &mut [u8]) -> () => resize_rows_body
);

#[inline(always)]
fn resize_rows_body(
    src: &[u8],
    in_w: usize,
    out_w: usize,
    cx: &(Vec<usize>, usize, Vec<i32>),
    tmp: &mut [u8],
) {
    // A tap count known at compile time unrolls the inner loop (most resizes have 2 to 10).
    match cx.1 {
        1 => rows_taps::<1>(src, in_w, out_w, cx, tmp),
        2 => rows_taps::<2>(src, in_w, out_w, cx, tmp),
        3 => rows_taps::<3>(src, in_w, out_w, cx, tmp),
        4 => rows_taps::<4>(src, in_w, out_w, cx, tmp),
        5 => rows_taps::<5>(src, in_w, out_w, cx, tmp),
        6 => rows_taps::<6>(src, in_w, out_w, cx, tmp),
        7 => rows_taps::<7>(src, in_w, out_w, cx, tmp),
        8 => rows_taps::<8>(src, in_w, out_w, cx, tmp),
        9 => rows_taps::<9>(src, in_w, out_w, cx, tmp),
        10 => rows_taps::<10>(src, in_w, out_w, cx, tmp),
        _ => rows_taps::<0>(src, in_w, out_w, cx, tmp),
    }
}

/// The horizontal pass with `K` taps per output (`K = 0`: the count `cx.1`, in a loop).
#[inline(always)]
fn rows_taps<const K: usize>(
    src: &[u8],
    in_w: usize,
    out_w: usize,
    cx: &(Vec<usize>, usize, Vec<i32>),
    tmp: &mut [u8],
) {
    let (starts, ksize, w) = cx;
    let ksize = if K == 0 { *ksize } else { K };
    let half = 1i32 << (PRECISION_BITS - 1);
    for (row, orow) in src
        .chunks_exact(in_w * 3)
        .zip(tmp.chunks_exact_mut(out_w * 3))
    {
        for ((&x0, k), o) in starts
            .iter()
            .zip(w.chunks_exact(ksize))
            .zip(orow.chunks_exact_mut(3))
        {
            let mut acc = [half; 3];
            for (p, &kv) in row[x0 * 3..(x0 + ksize) * 3].chunks_exact(3).zip(k) {
                acc[0] += p[0] as i32 * kv;
                acc[1] += p[1] as i32 * kv;
                acc[2] += p[2] as i32 * kv;
            }
            o[0] = clip8(acc[0]);
            o[1] = clip8(acc[1]);
            o[2] = clip8(acc[2]);
        }
    }
}

crate::simd::simd_fn!(
    /// The vertical pass: each output row a weighted sum of `ksize` input rows of `stride`
    /// bytes, accumulated across the row so that it runs in vector lanes.
    fn resize_cols(tmp: &[u8], stride: usize, cy: &(Vec<usize>, usize, Vec<i32>), acc: &mut [i32], out: &mut [u8]) -> () => resize_cols_body
);

#[inline(always)]
fn resize_cols_body(
    tmp: &[u8],
    stride: usize,
    cy: &(Vec<usize>, usize, Vec<i32>),
    acc: &mut [i32],
    out: &mut [u8],
) {
    let (starts, ksize, w) = cy;
    let half = 1i32 << (PRECISION_BITS - 1);
    for ((&y0, k), orow) in starts
        .iter()
        .zip(w.chunks_exact(*ksize))
        .zip(out.chunks_exact_mut(stride))
    {
        acc.fill(half);
        for (t, &kv) in k.iter().enumerate().filter(|(_, &kv)| kv != 0) {
            let row = &tmp[(y0 + t) * stride..(y0 + t + 1) * stride];
            for (a, &p) in acc.iter_mut().zip(row) {
                *a += p as i32 * kv;
            }
        }
        for (o, &a) in orow.iter_mut().zip(acc.iter()) {
            *o = clip8(a);
        }
    }
}

/// Antialiased bilinear resize of an 8-bit RGB image, bit-compatible with Pillow's
/// `Image.resize((w, h), Image.BILINEAR)`: the same taps, integer sums and per-pass rounding,
/// in loops without per-tap bounds checks (the vertical pass in vector lanes).
pub fn resize_bilinear(img: &RgbImage, out_w: usize, out_h: usize) -> RgbImage {
    assert!(out_w > 0 && out_h > 0, "resize to an empty image");
    let (in_w, in_h) = (img.width() as usize, img.height() as usize);
    let src = img.as_raw();

    // Horizontal pass (skipped when the width is unchanged, as Pillow does).
    let tmp: Vec<u8> = if out_w != in_w {
        let mut tmp = vec![0u8; out_w * in_h * 3];
        resize_rows(src, in_w, out_w, &flat_coeffs(in_w, out_w), &mut tmp);
        tmp
    } else {
        src.to_vec()
    };

    // Vertical pass.
    let out: Vec<u8> = if out_h != in_h {
        let stride = out_w * 3;
        let mut out = vec![0u8; stride * out_h];
        let mut acc = vec![0i32; stride];
        resize_cols(&tmp, stride, &flat_coeffs(in_h, out_h), &mut acc, &mut out);
        out
    } else {
        tmp
    };
    RgbImage::from_raw(out_w as u32, out_h as u32, out).expect("buffer size matches")
}

/// Resize per `size` (shorter side), or return the image unchanged for `None`.
pub fn resize_shorter(img: RgbImage, size: Option<usize>) -> RgbImage {
    match size {
        None => img,
        Some(s) => {
            let (w, h) = resized_size(img.width() as usize, img.height() as usize, s);
            if (w, h) == (img.width() as usize, img.height() as usize) {
                img
            } else {
                resize_bilinear(&img, w, h)
            }
        }
    }
}

/// `ToTensor` + `Normalize`: HWC `u8` → CHW `f32`, `(v/255 − mean)/std`, written into `out`
/// (length `3·h·w`).
pub fn normalize_into(img: &RgbImage, out: &mut [f32]) {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let plane = w * h;
    assert_eq!(out.len(), 3 * plane, "normalize_into: output length");
    let inv_std = IMAGENET_STD.map(|s| 1.0 / s);
    for (i, p) in img.as_raw().chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (p[c] as f32 / 255.0 - IMAGENET_MEAN[c]) * inv_std[c];
        }
    }
}

/// The jitter's random stream for one sample. SplitMix64-style mixing keeps nearby
/// (seed, epoch, index) triples uncorrelated.
fn jitter_rng(seed: u64, epoch: u64, index: u64) -> rand::rngs::StdRng {
    let mut z = seed ^ 0x9E37_79B9_7F4A_7C15;
    for v in [epoch, index] {
        z = z.wrapping_add(v).wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
    }
    rand::rngs::StdRng::seed_from_u64(z)
}

/// Applies colour jitter in place on the CHW tensor *before* normalisation (values in [0, 1]),
/// following torchvision's tensor formulas (grey = 0.299 R + 0.587 G + 0.114 B; each op clamps).
pub(crate) fn jitter_chw(
    chw01: &mut [f32],
    plane: usize,
    j: &ColorJitter,
    seed: u64,
    epoch: u64,
    index: u64,
) {
    let mut rng = jitter_rng(seed, epoch, index);
    let factor = |x: f32, rng: &mut rand::rngs::StdRng| -> Option<f32> {
        (x > 0.0).then(|| rng.gen_range((1.0 - x).max(0.0)..=1.0 + x))
    };
    let mut order = [0usize, 1, 2, 3];
    // Fisher–Yates with our own stream keeps the order reproducible.
    for i in (1..4).rev() {
        let k = rng.gen_range(0..=i);
        order.swap(i, k);
    }
    let b = factor(j.brightness, &mut rng);
    let c = factor(j.contrast, &mut rng);
    let s = factor(j.saturation, &mut rng);
    let h = (j.hue > 0.0).then(|| rng.gen_range(-j.hue..=j.hue));
    let (r, rest) = chw01.split_at_mut(plane);
    let (g, bl) = rest.split_at_mut(plane);
    let grey = |r: f32, g: f32, b: f32| 0.299 * r + 0.587 * g + 0.114 * b;
    for op in order {
        match op {
            0 => {
                if let Some(f) = b {
                    for v in r.iter_mut().chain(g.iter_mut()).chain(bl.iter_mut()) {
                        *v = (*v * f).clamp(0.0, 1.0);
                    }
                }
            }
            1 => {
                if let Some(f) = c {
                    let mean = (0..plane)
                        .map(|i| grey(r[i], g[i], bl[i]) as f64)
                        .sum::<f64>()
                        / plane as f64;
                    let m = mean as f32 * (1.0 - f);
                    for v in r.iter_mut().chain(g.iter_mut()).chain(bl.iter_mut()) {
                        *v = (*v * f + m).clamp(0.0, 1.0);
                    }
                }
            }
            2 => {
                if let Some(f) = s {
                    for i in 0..plane {
                        let gr = grey(r[i], g[i], bl[i]) * (1.0 - f);
                        r[i] = (r[i] * f + gr).clamp(0.0, 1.0);
                        g[i] = (g[i] * f + gr).clamp(0.0, 1.0);
                        bl[i] = (bl[i] * f + gr).clamp(0.0, 1.0);
                    }
                }
            }
            _ => {
                if let Some(dh) = h {
                    for i in 0..plane {
                        let (hh, ss, vv) = rgb_to_hsv(r[i], g[i], bl[i]);
                        let (nr, ng, nb) = hsv_to_rgb((hh + dh).rem_euclid(1.0), ss, vv);
                        r[i] = nr;
                        g[i] = ng;
                        bl[i] = nb;
                    }
                }
            }
        }
    }
}

fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let s = if max > 0.0 { d / max } else { 0.0 };
    let h = if d <= 0.0 {
        0.0
    } else if max == r {
        ((g - b) / d).rem_euclid(6.0) / 6.0
    } else if max == g {
        ((b - r) / d + 2.0) / 6.0
    } else {
        ((r - g) / d + 4.0) / 6.0
    };
    (h, s, max)
}

fn hsv_to_rgb(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let h6 = h * 6.0;
    let i = h6.floor();
    let f = h6 - i;
    let p = v * (1.0 - s);
    let q = v * (1.0 - s * f);
    let t = v * (1.0 - s * (1.0 - f));
    match (i as i32).rem_euclid(6) {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

/// The full per-sample transform of an already-resized image into `out` (CHW, normalised).
/// `epoch` and `index` only matter when jitter is on.
pub(crate) fn finish_into(
    img: &RgbImage,
    cfg: &TransformConfig,
    epoch: u64,
    index: u64,
    out: &mut [f32],
) {
    match &cfg.jitter {
        None => normalize_into(img, out),
        Some(j) => {
            let plane = img.width() as usize * img.height() as usize;
            for (i, p) in img.as_raw().chunks_exact(3).enumerate() {
                for c in 0..3 {
                    out[c * plane + i] = p[c] as f32 / 255.0;
                }
            }
            jitter_chw(out, plane, j, cfg.seed, epoch, index);
            for c in 0..3 {
                let (m, s) = (IMAGENET_MEAN[c], 1.0 / IMAGENET_STD[c]);
                for v in &mut out[c * plane..(c + 1) * plane] {
                    *v = (*v - m) * s;
                }
            }
        }
    }
}

/// Decode + resize: the expensive, epoch-independent part (what the loader's in-memory cache
/// stores), with JPEG DCT-domain scaling when `dct_scaling` (as in [`TransformConfig`]) and
/// `LIEPOSENET_JPEG_FULL_DECODE=1` is not set.
pub fn load_resized_with(
    path: &Path,
    size: Option<usize>,
    dct_scaling: bool,
) -> Result<RgbImage, DataError> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, "cannot read image", &e))?;
    load_resized_bytes(&bytes, path, size, dct_scaling)
}

/// Is the process told to decode every JPEG in full (`LIEPOSENET_JPEG_FULL_DECODE=1`)?
fn full_decode_forced() -> bool {
    static ENV: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ENV.get_or_init(|| std::env::var("LIEPOSENET_JPEG_FULL_DECODE").is_ok_and(|v| v == "1"))
}

/// The JPEG scale `1/k` for a `w × h` frame resized to `size` on its shorter side: the largest
/// `k` of 8, 4, 2 whose `ceil(w / k) × ceil(h / k)` still covers the target, so the final
/// resize only ever shrinks; `None` when even `k = 2` would be too small.
pub fn jpeg_scale(w: usize, h: usize, size: usize) -> Option<usize> {
    let (tw, th) = resized_size(w, h, size);
    [8, 4, 2]
        .into_iter()
        .find(|&k| w.div_ceil(k) >= tw && h.div_ceil(k) >= th)
}

/// Decode + resize of an in-memory PNG or JPEG (`path` names it in errors). A JPEG large enough
/// is decoded at 1/k ([`jpeg_scale`]) by `data::jpeg` when `dct_scaling`, then resized to the
/// exact target by the same Pillow-exact filter; any file that decoder does not take, or finds
/// broken, goes through the full decoder, which alone decides what is refused.
pub fn load_resized_bytes(
    bytes: &[u8],
    path: &Path,
    size: Option<usize>,
    dct_scaling: bool,
) -> Result<RgbImage, DataError> {
    if let Some(s) = size.filter(|_| dct_scaling && !full_decode_forced()) {
        if bytes.starts_with(&[0xFF, 0xD8]) {
            let scaled = super::jpeg::decode_scaled(bytes, path, |w, h| jpeg_scale(w, h, s));
            if let Ok(super::jpeg::Scaled::Image { img, frame, .. }) = scaled {
                // The target is the full frame's (the scaled size's aspect is rounded).
                let (w, h) = resized_size(frame.0, frame.1, s);
                return Ok(resize_bilinear(&img, w, h));
            }
        }
    }
    Ok(resize_shorter(decode_image_bytes(bytes, path)?, size))
}

/// Decode, resize and normalise one file into a fresh CHW tensor; returns `(data, h, w)`.
pub fn load_tensor(
    path: &Path,
    cfg: &TransformConfig,
) -> Result<(Vec<f32>, usize, usize), DataError> {
    let img = load_resized_with(path, cfg.resize, cfg.dct_scaling)?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut out = vec![0.0; 3 * w * h];
    finish_into(&img, cfg, 0, 0, &mut out);
    Ok((out, h, w))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_like_torchvision() {
        assert_eq!(resized_size(640, 480, 256), (341, 256));
        assert_eq!(resized_size(480, 640, 256), (256, 341));
        assert_eq!(resized_size(160, 120, 120), (160, 120));
        assert_eq!(resized_size(100, 100, 7), (7, 7));
    }

    #[test]
    fn coefficients_sum_to_one() {
        for (i, o) in [(640, 341), (480, 256), (120, 256), (7, 3), (3, 7)] {
            for (_, k) in pil_coeffs(i, o) {
                let s: i64 = k.iter().map(|&v| v as i64).sum();
                assert!(
                    (s - (1 << PRECISION_BITS)).abs() <= k.len() as i64,
                    "{i}->{o}: {s}"
                );
            }
        }
    }

    #[test]
    fn hsv_round_trip() {
        for &(r, g, b) in &[
            (0.2, 0.5, 0.9),
            (0.9, 0.1, 0.1),
            (0.3, 0.3, 0.3),
            (0.0, 1.0, 0.5),
        ] {
            let (h, s, v) = rgb_to_hsv(r, g, b);
            let (r2, g2, b2) = hsv_to_rgb(h, s, v);
            assert!((r - r2).abs() < 1e-6 && (g - g2).abs() < 1e-6 && (b - b2).abs() < 1e-6);
        }
    }

    #[test]
    fn jitter_is_deterministic_and_varies() {
        let plane = 16;
        let base: Vec<f32> = (0..3 * plane).map(|i| (i as f32 * 0.37).fract()).collect();
        let j = ColorJitter {
            hue: 0.1,
            ..ColorJitter::default()
        };
        let run = |e, i| {
            let mut v = base.clone();
            jitter_chw(&mut v, plane, &j, 7, e, i);
            v
        };
        assert_eq!(run(1, 2), run(1, 2));
        assert_ne!(run(1, 2), run(1, 3));
        assert_ne!(run(1, 2), run(2, 2));
        assert!(run(3, 4).iter().all(|v| (0.0..=1.0).contains(v)));
    }
}
