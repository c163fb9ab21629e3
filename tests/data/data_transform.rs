//! Decoding, resizing and normalisation, checked against torchvision/Pillow reference outputs
//! (tests/fixtures/data/make_resize_fixtures.py) and simple invariants.

use std::path::Path;

use crate::common::scratch::Scratch;
use image::RgbImage;
use lieposenet::data::transform::{
    decode_image, load_tensor, normalize_into, resize_bilinear, resize_shorter, resized_size,
    IMAGENET_MEAN, IMAGENET_STD,
};
use lieposenet::data::TransformConfig;

/// The input formula of make_resize_fixtures.py.
fn pattern(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        let (x, y) = (x as i64, y as i64);
        let v = |c: i64| {
            ((x * 37 + y * 91 + c * 53 + ((x * y) % 97) * 3 + ((x ^ (y * 7)) & 63)) % 256) as u8
        };
        image::Rgb([v(0), v(1), v(2)])
    })
}

fn fixture(name: &str) -> RgbImage {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/data")
        .join(name);
    image::open(&p).unwrap().into_rgb8()
}

fn diff_stats(a: &RgbImage, b: &RgbImage) -> (u8, f64) {
    assert_eq!(a.dimensions(), b.dimensions());
    let mut max = 0u8;
    let mut sum = 0u64;
    for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
        let d = x.abs_diff(*y);
        max = max.max(d);
        sum += d as u64;
    }
    (max, sum as f64 / a.as_raw().len() as f64)
}

#[test]
fn output_sizes() {
    assert_eq!(resized_size(640, 480, 256), (341, 256));
    let img = RgbImage::new(640, 480);
    let out = resize_shorter(img, Some(256));
    assert_eq!(out.dimensions(), (341, 256));
}

#[test]
fn matches_pillow_bit_for_bit() {
    // The fixtures' (width, height, shorter side after resizing).
    let sizes = [
        (640, 480, 256),
        (160, 120, 256),
        (37, 23, 16),
        (23, 37, 16),
        (50, 40, 40),
    ];
    for (w, h, s) in sizes {
        let want = fixture(&format!("resize_{w}x{h}_to_{s}.png"));
        let got = resize_shorter(pattern(w, h), Some(s));
        let (max, mean) = diff_stats(&got, &want);
        assert_eq!(max, 0, "{w}x{h} -> {s}: max diff {max}, mean {mean}");
    }
}

#[test]
fn image_crate_triangle_is_within_one_level() {
    // For the record: the `image` crate's Triangle filter (float weights, no intermediate
    // rounding) lands within one 8-bit level of Pillow here, like torchvision's tensor path.
    let want = fixture("resize_640x480_to_256.png");
    let tri = image::imageops::resize(
        &pattern(640, 480),
        341,
        256,
        image::imageops::FilterType::Triangle,
    );
    let (max, mean) = diff_stats(&tri, &want);
    println!("image::Triangle vs Pillow, 640x480 -> 341x256: max {max}, mean {mean:.3}");
    assert!(max <= 1 && mean < 0.3, "max {max}, mean {mean}");
}

#[test]
fn normalised_tensor_matches_torchvision() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/data/norm_37x23_to_16.f32");
    let bytes = std::fs::read(p).unwrap();
    let want: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let img = resize_shorter(pattern(37, 23), Some(16));
    assert_eq!(img.dimensions(), (25, 16));
    let mut got = vec![0.0; 3 * 25 * 16];
    normalize_into(&img, &mut got);
    assert_eq!(want.len(), got.len());
    let worst = want
        .iter()
        .zip(&got)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-5, "max |Δ| = {worst}");
}

#[test]
fn constant_image_stays_constant() {
    let img = RgbImage::from_pixel(64, 48, image::Rgb([200, 100, 30]));
    let out = resize_bilinear(&img, 85, 64);
    assert!(out.pixels().all(|p| p.0 == [200, 100, 30]));
    let out = resize_bilinear(&img, 7, 5);
    assert!(out.pixels().all(|p| p.0 == [200, 100, 30]));
    let mut t = vec![0.0; 3 * 7 * 5];
    normalize_into(&out, &mut t);
    for c in 0..3 {
        let want = ([200.0, 100.0, 30.0][c] / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        assert!(t[c * 35..(c + 1) * 35]
            .iter()
            .all(|v| (v - want).abs() < 1e-6));
    }
}

#[test]
fn gradient_stays_monotonic() {
    let img = RgbImage::from_fn(200, 150, |x, y| {
        image::Rgb([(x * 255 / 199) as u8, (y * 255 / 149) as u8, 128])
    });
    for (w, h) in [(267, 200), (53, 40), (400, 300)] {
        let out = resize_bilinear(&img, w, h);
        for y in 0..h as u32 {
            for x in 1..w as u32 {
                assert!(out.get_pixel(x, y)[0] >= out.get_pixel(x - 1, y)[0]);
            }
        }
        for x in 0..w as u32 {
            for y in 1..h as u32 {
                assert!(out.get_pixel(x, y)[1] >= out.get_pixel(x, y - 1)[1]);
            }
        }
        // The ends stay near the ends.
        assert!(out.get_pixel(0, 0)[0] < 8 && out.get_pixel(w as u32 - 1, 0)[0] > 247);
    }
}

#[test]
fn load_tensor_layout_is_chw() {
    let s = Scratch::new("tf-chw");
    let p = s.root().join("a.png");
    let img = RgbImage::from_fn(4, 2, |x, y| {
        image::Rgb([(x * 60) as u8, (y * 200) as u8, 7])
    });
    img.save(&p).unwrap();
    let cfg = TransformConfig {
        resize: None,
        ..TransformConfig::default()
    };
    let (t, h, w) = load_tensor(&p, &cfg).unwrap();
    assert_eq!((h, w), (2, 4));
    let at = |c: usize, y: usize, x: usize| t[c * 8 + y * 4 + x];
    let n = |v: f32, c: usize| (v / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
    assert!((at(0, 1, 3) - n(180.0, 0)).abs() < 1e-6);
    assert!((at(1, 1, 0) - n(200.0, 1)).abs() < 1e-6);
    assert!((at(2, 0, 2) - n(7.0, 2)).abs() < 1e-6);
}

#[test]
fn jpeg_decodes() {
    let s = Scratch::new("tf-jpg");
    let p = s.root().join("a.color.jpg");
    RgbImage::from_pixel(16, 8, image::Rgb([10, 200, 90]))
        .save(&p)
        .unwrap();
    let img = decode_image(&p).unwrap();
    assert_eq!(img.dimensions(), (16, 8));
    let px = img.get_pixel(5, 5).0;
    assert!(
        px[0].abs_diff(10) < 6 && px[1].abs_diff(200) < 6 && px[2].abs_diff(90) < 6,
        "{px:?}"
    );
}

#[test]
fn garbage_bytes_give_an_error_naming_the_file() {
    let s = Scratch::new("tf-garbage");
    let p = s.root().join("frame-000000.color.png");
    std::fs::write(&p, b"this is not an image at all").unwrap();
    let e = decode_image(&p).unwrap_err();
    assert_eq!(e.path, p);
    assert!(e.to_string().contains("frame-000000.color.png"), "{e}");
}

#[test]
fn truncated_png_gives_an_error_naming_the_file() {
    let s = Scratch::new("tf-trunc");
    let p = s.root().join("frame-000001.color.png");
    pattern(64, 48).save(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    for cut in [8, 40, bytes.len() / 2, bytes.len() - 13] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let e = decode_image(&p).unwrap_err();
        assert_eq!(e.path, p, "cut at {cut}: {e}");
    }
    // A flipped byte in the compressed data fails the CRC check.
    let mut bad = bytes.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x55;
    std::fs::write(&p, &bad).unwrap();
    assert_eq!(decode_image(&p).unwrap_err().path, p);
}

#[test]
fn missing_image_file() {
    let s = Scratch::new("tf-missing");
    let p = s.root().join("nope.png");
    let e = decode_image(&p).unwrap_err();
    assert_eq!(e.path, p);
    assert!(e.msg.contains("no such file"), "{e}");
}
