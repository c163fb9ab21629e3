//! The fuzz corpora as ordinary tests: every committed seed (`fuzz/seeds/<target>/`) and every
//! crash the fuzzer found (`fuzz/regressions/<target>/`) runs through the same function the
//! cargo-fuzz target calls (`lieposenet::fuzzing`), on stable Rust.
//!
//! `cargo test --release --test io -- --ignored make_seeds` rewrites the seeds:
//! copies of real files from `tests/fixtures/` (torchvision-written `.pth` files, their pickles,
//! safetensors, PNG frames) and small generated ones (checkpoints, JPEG frames, pose and split
//! files, loss and SE(3) inputs).

use lieposenet::fuzzing::TARGETS;
use lieposenet::io::Checkpoint;
use lieposenet::Tensor;
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

fn fuzz_dir(kind: &str, target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz")
        .join(kind)
        .join(target)
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|r| {
            r.flatten()
                .map(|e| e.path())
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn every_seed_and_regression_passes_its_target() {
    let mut total = 0;
    for (name, body) in TARGETS {
        let seeds = files(&fuzz_dir("seeds", name));
        assert!(
            !seeds.is_empty(),
            "fuzz/seeds/{name} is empty: run `cargo test --release --test io -- --ignored make_seeds`"
        );
        for f in seeds.iter().chain(&files(&fuzz_dir("regressions", name))) {
            let bytes = std::fs::read(f).unwrap();
            let r = catch_unwind(AssertUnwindSafe(|| body(&bytes)));
            assert!(r.is_ok(), "fuzz target {name} fails on {}", f.display());
            // Truncations reach the error paths the seed alone does not.
            for cut in [bytes.len() / 2, bytes.len().saturating_sub(1)] {
                let r = catch_unwind(AssertUnwindSafe(|| body(&bytes[..cut])));
                assert!(
                    r.is_ok(),
                    "fuzz target {name} fails on {} cut at {cut}",
                    f.display()
                );
            }
            total += 1;
        }
    }
    eprintln!("{total} corpus files replayed");
}

fn write(target: &str, name: &str, bytes: &[u8]) {
    let d = fuzz_dir("seeds", target);
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join(name), bytes).unwrap();
}

fn fixture(rel: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(rel),
    )
    .unwrap()
}

fn f32s(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f64s(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
#[ignore = "rewrites fuzz/seeds; run by hand"]
fn make_seeds() {
    // Real torch.save archives and their pickles.
    for f in ["dtypes.pth", "module.pth", "nested.pth"] {
        write("pth", f, &fixture(&format!("pth/{f}")));
    }
    for f in [
        "dtypes.pth",
        "module.pth",
        "nested.pth",
        "resnet34_stem_layer1.pth",
    ] {
        let z = fixture(&format!("pth/{f}"));
        let (_, pkl) = crate::common::io::unzip(&z)
            .into_iter()
            .find(|(n, _)| n.ends_with("/data.pkl"))
            .unwrap();
        write("pth_pickle", &format!("{f}.data.pkl"), &pkl);
    }
    // Real safetensors.
    for f in [
        "pth/nested_expected.safetensors",
        "pth/module_expected.safetensors",
        "pth/dtypes_expected.safetensors",
        "torch/linear.safetensors",
        "torch/relu.safetensors",
    ] {
        write(
            "safetensors",
            Path::new(f).file_name().unwrap().to_str().unwrap(),
            &fixture(f),
        );
    }
    // Checkpoints shaped like real ones, with and without a mid-epoch position.
    let t = |shape: &[usize], v: f32| {
        let n = shape.iter().product();
        Tensor::from_vec(shape, (0..n).map(|i| v + i as f32 * 0.25).collect())
    };
    let mut extra = BTreeMap::new();
    extra.insert("history".to_string(), "[]".to_string());
    let mut ck = Checkpoint {
        model: vec![
            ("conv1.weight".into(), t(&[2, 1, 1, 1], 0.5)),
            ("bn1.running_var".into(), t(&[2], 1.0)),
            ("fc.bias".into(), t(&[3], 1.0)),
        ],
        loss_params: vec![
            ("loss.s_t".into(), t(&[1], 0.0)),
            ("loss.s_r".into(), t(&[1], -3.0)),
        ],
        adam_m: vec![
            ("fc.bias".into(), t(&[3], 0.1)),
            ("loss.s_t".into(), t(&[1], 0.2)),
        ],
        adam_v: vec![
            ("fc.bias".into(), t(&[3], 0.3)),
            ("loss.s_t".into(), t(&[1], 0.4)),
        ],
        novelty: vec![],
        adam_step: 3,
        epoch: 1,
        config: serde_json::json!({"loss": "posenet-learned", "arch": "resnet18", "batch": 4}),
        extra,
    };
    write(
        "checkpoint",
        "end_of_epoch.safetensors",
        &ck.to_bytes().unwrap(),
    );
    ck.extra.insert(
        "epoch_progress".into(),
        r#"{"epoch":1,"step":2,"loss_sum_bits":4613937818241073152,"images":8,"skipped":0,"seconds":1.5,"order_fingerprint":42}"#.into(),
    );
    write(
        "checkpoint",
        "mid_epoch.safetensors",
        &ck.to_bytes().unwrap(),
    );
    // Frames; the image target reads its first byte as the resize target.
    let rgb = image::RgbImage::from_fn(9, 7, |x, y| {
        image::Rgb([(x * 28) as u8, (y * 36) as u8, ((x + y) * 9) as u8])
    });
    let enc = |img: image::DynamicImage, fmt: image::ImageFormat| {
        let mut buf = std::io::Cursor::new(Vec::new());
        img.write_to(&mut buf, fmt).unwrap();
        [vec![16u8], buf.into_inner()].concat()
    };
    use image::{DynamicImage as D, ImageFormat as F};
    let grey = D::ImageRgb8(rgb.clone()).into_luma8();
    let rgba = D::ImageRgb8(rgb.clone()).into_rgba8();
    write(
        "image_resize",
        "rgb.png",
        &enc(D::ImageRgb8(rgb.clone()), F::Png),
    );
    write(
        "image_resize",
        "grey.png",
        &enc(D::ImageLuma8(grey.clone()), F::Png),
    );
    write(
        "image_resize",
        "rgba.png",
        &enc(D::ImageRgba8(rgba), F::Png),
    );
    write("image_resize", "rgb.jpg", &enc(D::ImageRgb8(rgb), F::Jpeg));
    write(
        "image_resize",
        "grey.jpg",
        &enc(D::ImageLuma8(grey), F::Jpeg),
    );
    write(
        "image_resize",
        "fixture_23x37.png",
        &[vec![5u8], fixture("data/resize_23x37_to_16.png")].concat(),
    );
    // The layouts the scaled JPEG decoder reads (byte 0: target size in bits 0..6, the direct
    // decode's scale in bits 6..8), each small enough that load_resized_with scales it too.
    for (f, sel) in [
        ("jpeg_420_17x9.jpg", 4u8),
        ("jpeg_422_96x40.jpg", 8 | 64),
        ("jpeg_440_48x80.jpg", 8 | 128),
        ("jpeg_420_rst_75x61.jpg", 10),
        ("jpeg_420_scans_75x61.jpg", 10 | 64),
    ] {
        write(
            "image_resize",
            f,
            &[vec![sel], fixture(&format!("data/{f}"))].concat(),
        );
    }
    // Pose files: 7-Scenes' own formatting and the synthetic renderer's.
    write(
        "pose_txt",
        "sevenscenes.txt",
        b"9.9935108e-001\t-2.9576676e-002\t2.0137148e-002\t6.3051224e-003\t\n\
          3.0168142e-002\t9.9898338e-001\t-8.1995986e-003\t-3.8401470e-003\t\n\
          -1.9886231e-002\t8.7935519e-003\t9.9976343e-001\t-4.6038225e-002\t\n\
          0.0000000e+000\t0.0000000e+000\t0.0000000e+000\t1.0000000e+000\t\n",
    );
    write(
        "pose_txt",
        "synth.txt",
        b"9.318192993e-1\t1.827949772e-2\t3.624619337e-1\t2.241887574e0\t\n\
          -3.628814955e-1\t6.195402587e-2\t9.297734772e-1\t8.179229502e-1\t\n\
          -5.460183855e-3\t-9.979115986e-1\t6.436324845e-2\t1.167827116e0\t\n\
          0.000000000e0\t0.000000000e0\t0.000000000e0\t1.000000000e0\t\n",
    );
    // Split files.
    write("split_file", "train.txt", b"sequence1\nsequence2\n");
    write("split_file", "test.txt", b"Sequence3\r\n\r\nsequence 4\n");
    // Loss inputs: selector, then per image K outputs + t(3) + q(4), then loss parameters.
    for (sel, k) in [7usize, 7, 6, 7, 7, 28].into_iter().enumerate() {
        let mut v = Vec::new();
        for img in 0..2 {
            let s = if img == 0 { 1.0 } else { -0.7 };
            v.extend((0..k).map(|i| 0.1 * (i as f32 + 1.0) * s));
            v.extend([0.5, -1.0, 2.0, 0.9, 0.1, -0.3, 0.2]);
        }
        v.extend([0.0, -3.0]);
        write(
            "loss_grad",
            &format!("loss{sel}.bin"),
            &[vec![sel as u8], f32s(&v)].concat(),
        );
    }
    // SE(3) log: identity, a half turn (θ = π), a tiny angle, a generic pose.
    let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    let half = [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0];
    for (name, m, q, t) in [
        ("identity", id, [1.0, 0.0, 0.0, 0.0], [0.0; 3]),
        ("half_turn", half, [0.0, 1.0, 0.0, 0.0], [1.0, -2.0, 0.5]),
        ("tiny", id, [1.0, 1e-9, -2e-9, 0.0], [1e-3, 0.0, 0.0]),
        ("generic", id, [0.8, 0.2, -0.4, 0.4], [3.0, 1.0, -7.0]),
    ] {
        let v: Vec<f64> = m.iter().chain(&q).chain(&t).copied().collect();
        write("se3_log", &format!("{name}.bin"), &f64s(&v));
    }
}

#[test]
#[ignore = "rewrites fuzz/seeds of the layout parsers; run by hand"]
fn make_layout_seeds() {
    use crate::common::data::{all_layouts, tiny_scene_as};
    let s = crate::common::scratch::Scratch::new("layout-seeds");
    let l = all_layouts(None);
    let cam = tiny_scene_as(&s.path("cam"), 3, l[1].1);
    let col = tiny_scene_as(&s.path("col"), 3, l[2].1);
    let bin = tiny_scene_as(&s.path("bin"), 3, l[3].1);
    let read = |p: PathBuf| std::fs::read(p).unwrap();
    write(
        "cambridge_txt",
        "train.txt",
        &read(cam.join("dataset_train.txt")),
    );
    // The real files' spacing: a header line with a comma list, CRLF endings.
    write(
        "cambridge_txt",
        "crlf.txt",
        b"Visual Landmark Dataset V1\r\nImageFile, Camera Position [X Y Z W P Q R]\r\n\r\n\
          seq1/frame00001.png 26.69 -29.51 1.99 0.68 0.69 -0.17 0.16\r\n",
    );
    write(
        "colmap_txt",
        "images.txt",
        &read(col.join("sparse/0/images.txt")),
    );
    write(
        "colmap_txt",
        "cameras.txt",
        &read(col.join("sparse/0/cameras.txt")),
    );
    write(
        "colmap_txt",
        "points.txt",
        b"# one image with 2-D points\n1 1 0 0 0 0.5 -1 2 1 a b.jpg\n10.5 20.25 -1 3.0 4.0 17\n",
    );
    write(
        "colmap_bin",
        "images.bin",
        &read(bin.join("sparse/0/images.bin")),
    );
    write(
        "colmap_bin",
        "cameras.bin",
        &read(bin.join("sparse/0/cameras.bin")),
    );
}
