//! The DCT-domain scaled JPEG decoder (`data::jpeg`) against the `image` crate's full decode of
//! the same bytes, box-averaged: 4:4:4 and grey from the `image` encoder, 4:2:0, 4:2:2, 4:4:0,
//! restart intervals, one component per scan and progressive from the fixtures of
//! make_jpeg_fixtures.py; the scale choice, the fallbacks, and hostile bytes.
//!
//! Bounds (u8 levels, over output pixels whose k × k cell lies inside the frame; the edge
//! outputs of a frame not a multiple of k also average the encoder's padding, and are only
//! checked for size):
//! - grey: ours is the exact mean of the IDCT rounded once, the reference the mean of the full
//!   decoder's rounded integer IDCT: 0.5 of rounding plus its IDCT error; measured ≤ 0.75,
//!   mean 0.25 (the rounding alone); bound 1.
//! - colour 4:4:4, in gamut: the reference converts each pixel and rounds, we convert the
//!   means of the rounded Y, Cb, Cr planes: 0.5 + 1.772 · 0.5 of rounding beside the IDCT
//!   error; measured ≤ 2.25 (mean ≤ 0.55), luma ≤ 1.3; bounds 2.5 (0.6), 1.5.
//! - chroma-subsampled (4:2:0, 4:2:2, 4:4:0, restarts): zune-jpeg upsamples chroma with a
//!   triangle filter before the mean that we take from the chroma samples themselves. The luma
//!   derived from RGB does not see chroma and keeps the tight bound (measured ≤ 1.2, bound
//!   1.5); R, G, B get a loose one (measured ≤ 7 at 1/2, means ≤ 0.82; bounds 8, 1).
//!
//! Out of gamut the two orders of converting and averaging part further (a clamped pixel
//! counts at its clamped value in the full decode only): the pink-noise frames of
//! `benches/jpeg_vs_pil.sh` reach 12 levels.

use std::path::Path;

use crate::common::scratch::Scratch;
use image::{GrayImage, RgbImage};
use lieposenet::data::jpeg::{decode_scaled, Scaled};
use lieposenet::data::transform::{
    jpeg_scale, load_resized_bytes, load_resized_with, resized_size, MAX_FRAME_SIDE,
};

fn fixture(name: &str) -> Vec<u8> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/data")
        .join(name);
    std::fs::read(&p).unwrap()
}

/// A smooth colour field with texture, inside the gamut (as make_jpeg_fixtures.py).
fn picture(w: u32, h: u32) -> RgbImage {
    let mut s = 0x9E37_79B9u32;
    RgbImage::from_fn(w, h, |x, y| {
        s = s.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        let noise = ((s >> 24) as f64 - 128.0) / 10.0;
        let v = |c: f64| {
            let a = 60.0 * (x as f64 / 9.0 + c).sin() * (y as f64 / 13.0 - c).cos();
            (128.0 + 0.6 * a + noise).clamp(30.0, 225.0) as u8
        };
        image::Rgb([v(0.0), v(1.0), v(2.0)])
    })
}

fn encode_rgb(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode_image(img)
        .unwrap();
    out
}

fn encode_grey(img: &GrayImage) -> Vec<u8> {
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
        .encode_image(img)
        .unwrap();
    out
}

fn scaled(bytes: &[u8], k: usize) -> RgbImage {
    match decode_scaled(bytes, Path::new("t.jpg"), |_, _| Some(k)).unwrap() {
        Scaled::Image { img, k: got, .. } => {
            assert_eq!(got, k);
            img
        }
        Scaled::NotApplicable(why) => panic!("not applicable: {why}"),
    }
}

/// Max and mean |ours − box mean of the full decode| per channel (R, G, B, luma), over the
/// output pixels whose k × k cell lies inside the frame, and their count.
fn versus_full(bytes: &[u8], k: usize) -> ([f64; 4], [f64; 4], usize) {
    let full = image::load_from_memory(bytes).unwrap().into_rgb8();
    let ours = scaled(bytes, k);
    let (w, h) = (full.width() as usize, full.height() as usize);
    assert_eq!(
        (ours.width() as usize, ours.height() as usize),
        (w.div_ceil(k), h.div_ceil(k))
    );
    let luma = |p: [f64; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    let (mut max, mut sum, mut n) = ([0f64; 4], [0f64; 4], 0usize);
    for oy in 0..h / k {
        for ox in 0..w / k {
            let mut m = [0f64; 3];
            for y in oy * k..(oy + 1) * k {
                for x in ox * k..(ox + 1) * k {
                    let p = full.get_pixel(x as u32, y as u32).0;
                    for c in 0..3 {
                        m[c] += p[c] as f64 / (k * k) as f64;
                    }
                }
            }
            let o = ours.get_pixel(ox as u32, oy as u32).0.map(|v| v as f64);
            let d = [
                (o[0] - m[0]).abs(),
                (o[1] - m[1]).abs(),
                (o[2] - m[2]).abs(),
                (luma(o) - luma(m)).abs(),
            ];
            for c in 0..4 {
                max[c] = max[c].max(d[c]);
                sum[c] += d[c];
            }
            n += 1;
        }
    }
    (max, sum.map(|s| s / n as f64), n)
}

/// The bounds; the means only over 100 pixels or more (a 17×9 frame has 8 at 1/4).
fn check(name: &str, bytes: &[u8], k: usize, max_rgb: f64, mean_rgb: f64, max_luma: f64) {
    let (max, mean, n) = versus_full(bytes, k);
    let msg = format!("{name} at 1/{k}: max {max:.2?}, mean {mean:.3?} over {n}");
    assert!(max[..3].iter().all(|&m| m <= max_rgb), "{msg}");
    assert!(max[3] <= max_luma, "{msg}");
    if n >= 100 {
        assert!(mean[..3].iter().all(|&m| m <= mean_rgb), "{msg}");
        assert!(mean[3] <= 0.5, "{msg}");
    }
}

#[test]
fn colour_444_and_grey_match_the_box_mean_of_the_full_decode() {
    for (w, h) in [(1023, 577), (17, 9)] {
        let rgb = encode_rgb(&picture(w, h));
        let grey = encode_grey(&image::imageops::grayscale(&picture(w, h)));
        for k in [2, 4, 8] {
            check(&format!("{w}x{h} 4:4:4"), &rgb, k, 2.5, 0.6, 1.5);
            let (max, mean, n) = versus_full(&grey, k);
            assert!(
                max[0] <= 1.0 && (n < 100 || mean[0] <= 0.3),
                "{w}x{h} grey 1/{k}: {max:?} {mean:?}"
            );
        }
    }
}

#[test]
fn subsampled_layouts_and_restarts_match_the_full_decode() {
    for name in [
        "jpeg_420_259x131.jpg",
        "jpeg_420_17x9.jpg",
        "jpeg_422_96x40.jpg",
        "jpeg_440_48x80.jpg",
        "jpeg_420_rst_75x61.jpg",
    ] {
        let bytes = fixture(name);
        for k in [2, 4, 8] {
            check(name, &bytes, k, 8.0, 1.0, 1.5);
        }
    }
}

#[test]
fn one_component_per_scan_gives_the_same_pixels() {
    // jpegtran rewrote the restart file losslessly as three one-component scans (libjpeg
    // decodes both to identical pixels): same coefficients, so the same output bit for bit.
    // Not against the image crate: zune-jpeg 0.5.15 decodes such files wrongly (a mean error
    // of about 100 levels).
    let (scans, whole) = (
        fixture("jpeg_420_scans_75x61.jpg"),
        fixture("jpeg_420_rst_75x61.jpg"),
    );
    assert_eq!(scans.windows(2).filter(|w| w == &[0xFF, 0xDA]).count(), 3);
    for k in [2, 4, 8] {
        assert!(scaled(&scans, k) == scaled(&whole, k), "1/{k}");
    }
}

#[test]
fn restart_markers_are_read() {
    // A DRI segment is present, and RST0..RST7 all occur in the entropy data.
    let b = fixture("jpeg_420_rst_75x61.jpg");
    assert!(b.windows(2).any(|w| w == [0xFF, 0xDD]));
    for n in 0..8u8 {
        assert!(b.windows(2).any(|w| w == [0xFF, 0xD0 + n]), "RST{n}");
    }
}

#[test]
fn the_scale_is_the_largest_that_still_covers_the_target() {
    assert_eq!(jpeg_scale(1920, 1080, 256), Some(4)); // 480×270 ≥ 455×256; 240×135 is not
    assert_eq!(jpeg_scale(1024, 576, 256), Some(2)); // 512×288
    assert_eq!(jpeg_scale(640, 480, 256), None); // 320×240 < 341×256
    assert_eq!(jpeg_scale(4032, 3024, 256), Some(8)); // 504×378 ≥ 341×256
    assert_eq!(jpeg_scale(2041, 2041, 256), Some(8)); // ceil(2041 / 8) = 256: exactly the target
    assert_eq!(jpeg_scale(2040, 2040, 256), Some(4)); // 255 at 1/8 is one short
    assert_eq!(jpeg_scale(512, 512, 256), Some(2));
    assert_eq!(jpeg_scale(511, 511, 256), Some(2)); // ceil(511 / 2) = 256
    assert_eq!(jpeg_scale(510, 510, 256), None);
}

#[test]
fn load_resized_scales_large_jpegs_and_stays_close() {
    let s = Scratch::new("jpeg-load");
    let p = s.path("frame.jpg");
    std::fs::write(&p, encode_rgb(&picture(1023, 577))).unwrap();
    let want = resized_size(1023, 577, 256);
    let fast = load_resized_with(&p, Some(256), true).unwrap();
    let full = load_resized_with(&p, Some(256), false).unwrap();
    assert_eq!((fast.width() as usize, fast.height() as usize), want);
    assert_eq!(fast.dimensions(), full.dimensions());
    let d: Vec<u8> = fast
        .as_raw()
        .iter()
        .zip(full.as_raw())
        .map(|(a, b)| a.abs_diff(*b))
        .collect();
    let mean = d.iter().map(|&v| v as f64).sum::<f64>() / d.len() as f64;
    let max = *d.iter().max().unwrap();
    // Not the same filter: a box of k then a triangle against one wide triangle, apart by the
    // texture's amplitude at most (±13 levels here), by about 1.7 on average.
    assert!(max <= 16 && mean <= 2.5, "max {max}, mean {mean}");
    assert_ne!(fast, full, "the scaled path was not taken");
}

#[test]
fn progressive_and_small_frames_take_the_full_decoder() {
    let prog = fixture("jpeg_progressive_48x32.jpg");
    let r = decode_scaled(&prog, Path::new("p.jpg"), |_, _| Some(2)).unwrap();
    assert!(matches!(r, Scaled::NotApplicable(ref w) if w.contains("progressive")));
    let p = Path::new("p.jpg");
    assert_eq!(
        load_resized_bytes(&prog, p, Some(16), true).unwrap(),
        load_resized_bytes(&prog, p, Some(16), false).unwrap()
    );
    // 17×9 to 8: no k covers the 15×8 target, so the full path, bit for bit.
    let small = fixture("jpeg_420_17x9.jpg");
    assert_eq!(
        load_resized_bytes(&small, p, Some(8), true).unwrap(),
        load_resized_bytes(&small, p, Some(8), false).unwrap()
    );
}

/// The frame header's offset (SOF0) in a JPEG.
fn sof(b: &[u8]) -> usize {
    b.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap()
}

#[test]
fn other_colour_spaces_are_not_applicable() {
    let base = encode_rgb(&picture(32, 16));
    // Components named R, G, B (in the frame and the scan header alike).
    let mut rgb = base.clone();
    let f = sof(&rgb);
    for (i, id) in [b'R', b'G', b'B'].into_iter().enumerate() {
        rgb[f + 10 + 3 * i] = id;
    }
    let sos = rgb.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    for (i, id) in [b'R', b'G', b'B'].into_iter().enumerate() {
        rgb[sos + 5 + 2 * i] = id;
    }
    // An Adobe APP14 segment saying "no transform" (RGB) right after SOI.
    let mut adobe = base[..2].to_vec();
    adobe.extend_from_slice(&[0xFF, 0xEE, 0, 14]);
    adobe.extend_from_slice(b"Adobe\0\x64\0\0\0\0\0");
    adobe.extend_from_slice(&base[2..]);
    // 12-bit samples.
    let mut twelve = base.clone();
    twelve[sof(&base) + 4] = 12;
    for (what, b) in [("RGB", rgb), ("Adobe", adobe), ("12-bit", twelve)] {
        let r = decode_scaled(&b, Path::new("c.jpg"), |_, _| Some(2)).unwrap();
        assert!(matches!(r, Scaled::NotApplicable(_)), "{what}: {r:?}");
    }
}

#[test]
fn a_huge_header_is_refused_before_allocating() {
    let mut b = encode_rgb(&picture(16, 16));
    let f = sof(&b);
    b[f + 5..f + 9].copy_from_slice(&[0xFF, 0xFF, 0xFF, 0xFF]);
    let e = decode_scaled(&b, Path::new("big.jpg"), |_, _| Some(8)).unwrap_err();
    assert!(e.to_string().starts_with("big.jpg"), "{e}");
    assert!(e.to_string().contains(&MAX_FRAME_SIDE.to_string()), "{e}");
}

/// Every error names the file; nothing panics (a panic fails the test).
fn hostile(bytes: &[u8], path: &Path) -> bool {
    let name = path.display().to_string();
    let r = decode_scaled(bytes, path, |_, _| Some(2));
    if let Err(e) = &r {
        assert!(e.to_string().starts_with(&name), "{e}");
    }
    match load_resized_bytes(bytes, path, Some(4), true) {
        Ok(img) => assert!(img.width() > 0 && img.height() > 0),
        Err(e) => assert!(e.to_string().starts_with(&name), "{e}"),
    }
    r.is_err()
}

#[test]
fn truncated_and_corrupted_files_fail_cleanly() {
    let p = Path::new("broken/frame.jpg");
    for bytes in [
        fixture("jpeg_420_rst_75x61.jpg"),
        fixture("jpeg_420_scans_75x61.jpg"),
        encode_rgb(&picture(40, 24)),
    ] {
        // Every truncation: an error from wherever the data stop (none decodes as if whole).
        for n in 0..bytes.len() - 2 {
            assert!(
                hostile(&bytes[..n], p),
                "cut at {n} of {} decoded",
                bytes.len()
            );
        }
        // Bit flips all over (headers and entropy data), and 0xFF bytes forged in.
        let mut s = 12345u64;
        for i in 0..3000 {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
            let mut b = bytes.clone();
            let at = (s >> 33) as usize % b.len();
            if i % 5 == 0 {
                b[at] = 0xFF;
            } else {
                b[at] ^= 1 << ((s >> 29) & 7);
            }
            hostile(&b, p);
        }
    }
}
