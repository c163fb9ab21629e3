//! The bodies of the fuzz targets in `fuzz/` (one function per target, each taking arbitrary
//! bytes and panicking only on a real defect), kept in the library so that
//! `tests/io/fuzz_replay.rs` replays the committed corpora through exactly the same checks on
//! stable Rust, where cargo-fuzz cannot run.

use std::io::{Cursor, Write};
use std::path::Path;

use crate::data::jpeg;
use crate::data::transform::{load_resized_bytes, normalize_into, resized_size};
use crate::io::{self, Checkpoint, Globals};
use crate::lie::{quat, se3, so3, Se3};
use crate::loss::{build, LOSS_NAMES};
use crate::Pose;
use nalgebra::{Matrix3, Vector3, Vector4};

/// A target: its name in `fuzz/` and its body.
pub type Target = (&'static str, fn(&[u8]));

/// Every target by name, for the replay test.
pub const TARGETS: [Target; 12] = [
    ("pth", pth),
    ("pth_pickle", pth_pickle),
    ("safetensors", safetensors),
    ("checkpoint", checkpoint),
    ("pose_txt", pose_txt),
    ("split_file", split_file),
    ("image_resize", image_resize),
    ("loss_grad", loss_grad),
    ("se3_log", se3_log),
    ("cambridge_txt", cambridge_txt),
    ("colmap_txt", colmap_txt),
    ("colmap_bin", colmap_bin),
];

/// Arbitrary bytes as a `.pth` (both global policies) and through `load_weights`' format
/// detection: errors name the file; no panic, no runaway allocation.
pub fn pth(data: &[u8]) {
    for r in [
        io::parse_pth_bytes(data, "fuzz.pth"),
        io::parse_pth_bytes_with(data, "fuzz.pth", Some("state_dict"), Globals::Any),
        io::parse_pth_bytes_with(data, "fuzz.pth", None, Globals::Any),
    ] {
        if let Err(e) = r {
            assert!(e.to_string().starts_with("fuzz.pth"), "{e}");
        }
    }
    let _ = io::parse_weights_bytes(data, "fuzz.bin");
}

/// Arbitrary bytes as the `data.pkl` of an otherwise valid torch.save archive with two small
/// storages, so the fuzzer reaches the pickle interpreter and the tensor builder directly
/// instead of stopping at the zip's CRC check.
pub fn pth_pickle(data: &[u8]) {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let storage0: Vec<u8> = (0..16u32).flat_map(|i| (i as f32).to_le_bytes()).collect();
    let entries: [(&str, &[u8]); 4] = [
        ("archive/data.pkl", data),
        ("archive/byteorder", b"little"),
        ("archive/data/0", &storage0),
        ("archive/data/1", &[1, 2, 3, 4, 5, 6, 7, 8]),
    ];
    for (name, bytes) in entries {
        w.start_file(name, opts).expect("in-memory zip");
        w.write_all(bytes).expect("in-memory zip");
    }
    let z = w.finish().expect("in-memory zip").into_inner();
    let strict = io::parse_pth_bytes(&z, "fuzz.pth");
    let any = io::parse_pth_bytes_with(&z, "fuzz.pth", None, Globals::Any);
    // Refusing foreign globals only ever turns a success into an error, never the reverse.
    if let Ok(t) = &strict {
        assert_eq!(
            any.as_ref().ok(),
            Some(t),
            "the global policy changed the tensors"
        );
    }
}

/// Arbitrary bytes as a safetensors state dict: an error names the file; a success holds
/// tensors whose data match their shapes.
pub fn safetensors(data: &[u8]) {
    match io::parse_safetensors_bytes(data, "fuzz.safetensors") {
        Ok((tensors, _)) => {
            for (_, t) in tensors {
                assert_eq!(t.shape().iter().product::<usize>(), t.len());
            }
        }
        Err(e) => assert!(e.to_string().starts_with("fuzz.safetensors"), "{e}"),
    }
}

/// The training-checkpoint reader: an error names the file; a checkpoint that loads is
/// self-consistent and serialises and reloads to the same value, bit for bit.
pub fn checkpoint(data: &[u8]) {
    match Checkpoint::from_bytes(data, "fuzz.ckpt") {
        Ok(c) => {
            let all = c
                .model
                .iter()
                .chain(&c.loss_params)
                .chain(&c.adam_m)
                .chain(&c.adam_v);
            for (_, t) in all {
                assert_eq!(t.shape().iter().product::<usize>(), t.len());
            }
            let bytes = c
                .to_bytes()
                .expect("a checkpoint that loads also serialises");
            let back = Checkpoint::from_bytes(&bytes, "again").expect("and reloads");
            let bits = |c: &Checkpoint| -> Vec<(String, Vec<usize>, Vec<u32>)> {
                c.model
                    .iter()
                    .chain(&c.loss_params)
                    .chain(&c.adam_m)
                    .chain(&c.adam_v)
                    .map(|(n, t)| {
                        let b = t.data().iter().map(|v| v.to_bits()).collect();
                        (n.clone(), t.shape().to_vec(), b)
                    })
                    .collect()
            };
            assert!(bits(&back) == bits(&c), "the reloaded checkpoint differs");
            assert_eq!((back.epoch, back.adam_step), (c.epoch, c.adam_step));
            assert_eq!(back.extra, c.extra);
        }
        Err(e) => assert!(e.to_string().starts_with("fuzz.ckpt"), "{e}"),
    }
}

/// The 7-Scenes pose-file parser: any input either fails with a message or yields a finite
/// rigid pose.
pub fn pose_txt(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    match crate::data::parse_pose_text(&text) {
        Ok(p) => {
            assert!(p.t.iter().all(|v| v.is_finite()));
            let n: f64 = p.q.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-9, "quaternion norm² {n}");
            assert!(p.q[0] >= 0.0);
        }
        Err(msg) => assert!(!msg.is_empty()),
    }
}

/// The split-file parser (`TrainSplit.txt`): distinct sequence numbers, or an error naming
/// the file.
pub fn split_file(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    match crate::data::parse_split_text(&text, Path::new("fuzz/TrainSplit.txt")) {
        Ok(seqs) => {
            assert!(!seqs.is_empty());
            for (i, a) in seqs.iter().enumerate() {
                assert!(!seqs[..i].contains(a), "sequence {a} listed twice");
            }
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with("fuzz/TrainSplit.txt"), "{msg}");
        }
    }
}

/// Image decode (PNG / JPEG) + torchvision-style resize + normalisation, through the loader's
/// `load_resized_bytes` (so a JPEG large enough for its target takes the DCT-scaled decoder),
/// and the scaled decoder itself at 1/2, 1/4 or 1/8 whatever the target. The first byte picks
/// the target size (1..=64, bits 0..6) and the scale (bits 6..8); pictures declaring more than
/// 1 M pixels in, or 256 k out, are skipped before decoding, so the fuzzer's time and memory
/// limits measure our code, not the picture's size (a 9×39431 JPEG resized to 17×74480 took
/// 10 s under ASan on a loaded machine).
pub fn image_resize(data: &[u8]) {
    let Some((&sel, bytes)) = data.split_first() else {
        return;
    };
    let size = 1 + (sel as usize % 64);
    let path = Path::new("fuzz/frame.png");
    let mut dims = None;
    if let Ok(r) = image::ImageReader::new(Cursor::new(bytes)).with_guessed_format() {
        if let Ok((w, h)) = r.into_dimensions() {
            let (w, h) = (w.max(1) as usize, h.max(1) as usize);
            let out = resized_size(w, h, size);
            if w as u64 * h as u64 > 1 << 20 || out.0 as u64 * out.1 as u64 > 1 << 18 {
                return;
            }
            dims = Some((w, h));
        }
    }
    let k = [2, 4, 8, 2][sel as usize >> 6];
    match jpeg::decode_scaled(bytes, path, |w, h| (w * h <= 1 << 20).then_some(k)) {
        Ok(jpeg::Scaled::Image { img, k, frame }) => {
            let want = (frame.0.div_ceil(k) as u32, frame.1.div_ceil(k) as u32);
            assert_eq!(img.dimensions(), want);
        }
        Ok(jpeg::Scaled::NotApplicable(why)) => assert!(!why.is_empty()),
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with("fuzz/frame.png"), "{msg}");
        }
    }
    match load_resized_bytes(bytes, path, Some(size), true) {
        Ok(r) => {
            let (w, h) = (r.width() as usize, r.height() as usize);
            if let Some((fw, fh)) = dims {
                assert_eq!((w, h), resized_size(fw, fh, size));
            }
            if w == 0 || h == 0 {
                return;
            }
            let mut t = vec![0.0f32; 3 * w * h];
            normalize_into(&r, &mut t);
            assert!(t.iter().all(|v| v.is_finite()));
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with("fuzz/frame.png"), "{msg}");
        }
    }
}

/// Every pose loss's `value_and_grad` on arbitrary floats. Byte 0 picks the loss; then per
/// image K outputs and a target (t, q) as f32; leftover floats become the loss parameters.
/// Never panics; with moderate inputs (|x| ≤ 20, quaternion outputs of norm ≥ 1e-3, |t| ≤ 1e3)
/// the value and every gradient are finite.
pub fn loss_grad(data: &[u8]) {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    let mut loss = build(LOSS_NAMES[sel as usize % LOSS_NAMES.len()]).expect("a known loss");
    let k = loss.num_outputs();
    let floats: Vec<f32> = rest
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
        .collect();
    let per = k + 7;
    let b = (floats.len() / per).min(8);
    if b == 0 {
        return;
    }
    let mut outputs = Vec::with_capacity(b * k);
    let mut targets = Vec::with_capacity(b);
    for c in floats.chunks_exact(per).take(b) {
        outputs.extend_from_slice(&c[..k]);
        let t = [c[k] as f64, c[k + 1] as f64, c[k + 2] as f64];
        let q = [
            c[k + 3] as f64,
            c[k + 4] as f64,
            c[k + 5] as f64,
            c[k + 6] as f64,
        ];
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let q = if n.is_finite() && n > 1e-6 {
            let s = if q[0] < 0.0 { -1.0 } else { 1.0 } / n;
            [q[0] * s, q[1] * s, q[2] * s, q[3] * s]
        } else {
            [1.0, 0.0, 0.0, 0.0]
        };
        targets.push(Pose { t, q });
    }
    let mut extra = floats[b * per..].iter().copied();
    for p in loss.params_mut() {
        for v in p.value.iter_mut() {
            if let Some(x) = extra.next() {
                *v = x;
            }
        }
    }
    let mut d_out = vec![0.0f32; b * k];
    let mut d_params: Vec<Vec<f32>> = loss
        .params()
        .iter()
        .map(|p| vec![0.0; p.value.len()])
        .collect();
    let value = loss.value_and_grad(&outputs, &targets, &mut d_out, &mut d_params);
    let moderate = |x: f32| x.is_finite() && x.abs() <= 20.0;
    let quat_ok = |o: &[f32]| {
        loss.name() == "logq" || o[3..7].iter().map(|v| v * v).sum::<f32>().sqrt() >= 1e-3
    };
    let sane = outputs.iter().all(|&x| moderate(x))
        && outputs.chunks(k).all(quat_ok)
        && loss
            .params()
            .iter()
            .all(|p| p.value.iter().all(|&x| moderate(x)))
        && targets.iter().all(|p| p.t.iter().all(|x| x.abs() <= 1e3));
    if sane {
        let name = loss.name();
        assert!(value.is_finite(), "{name}: value {value}");
        assert!(
            d_out.iter().all(|x| x.is_finite()),
            "{name}: d_out {d_out:?}"
        );
        assert!(
            d_params.iter().flatten().all(|x| x.is_finite()),
            "{name}: d_params {d_params:?}"
        );
    }
}

/// SE(3)/SO(3) log on arbitrary f64s: never panics; on any real rigid transform it is finite,
/// |φ| ≤ π, its Jacobian is finite, and exp(log T) = T.
pub fn se3_log(data: &[u8]) {
    let v: Vec<f64> = data
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    if v.len() < 9 {
        return;
    }
    let m = Matrix3::from_row_slice(&v[..9]);
    let phi = so3::log(&m);
    if m.iter().all(|x| x.is_finite()) && m.abs().max() < 1e150 {
        assert!(phi.iter().all(|x| x.is_finite()), "{m:?} -> {phi:?}");
    }
    if v.len() < 16 {
        return;
    }
    let q = Vector4::new(v[9], v[10], v[11], v[12]);
    let t = Vector3::new(v[13], v[14], v[15]);
    let n = q.norm();
    let rigid = n.is_finite() && n > 1e-150 && n < 1e150;
    if !rigid || !t.iter().all(|x| x.is_finite() && x.abs() < 1e6) {
        return;
    }
    let tr = Se3::from_quat(&quat::normalize(&q).q, t);
    let xi = tr.log();
    assert!(xi.iter().all(|x| x.is_finite()), "{tr:?} -> {xi:?}");
    let phi = Vector3::new(xi[3], xi[4], xi[5]);
    assert!(
        phi.norm() <= std::f64::consts::PI * (1.0 + 1e-15),
        "{phi:?}"
    );
    assert!(se3::left_jacobian_inv(&xi).iter().all(|x| x.is_finite()));
    let back = Se3::exp(&xi);
    let err = (back.matrix() - tr.matrix()).abs().max();
    assert!(err <= 1e-12 * (1.0 + t.norm()), "exp(log T) off by {err}");
}

/// A parsed pose must be finite with a unit quaternion whose w ≥ 0.
fn check_pose(p: &Pose) {
    assert!(p.t.iter().all(|v| v.is_finite()), "{p:?}");
    let n: f64 = p.q.iter().map(|v| v * v).sum();
    assert!((n - 1.0).abs() < 1e-9, "quaternion norm² {n}");
    assert!(p.q[0] >= 0.0, "{p:?}");
}

/// The Cambridge Landmarks split-file parser: image lines with distinct names and valid poses,
/// or an error naming the file.
pub fn cambridge_txt(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let path = Path::new("fuzz/dataset_train.txt");
    match crate::data::cambridge::parse_split_text(&text, path) {
        Ok(entries) => {
            assert!(!entries.is_empty());
            let mut names: Vec<&str> = entries.iter().map(|e| e.image.as_str()).collect();
            names.sort_unstable();
            let n = names.len();
            names.dedup();
            assert_eq!(names.len(), n, "an image listed twice was accepted");
            entries.iter().for_each(|e| check_pose(&e.pose));
        }
        Err(e) => assert!(e.to_string().starts_with("fuzz/dataset_train.txt"), "{e}"),
    }
}

/// COLMAP's text model parsers (`images.txt`, `cameras.txt`) on the same bytes: valid poses
/// and cameras with their models' parameter counts, or errors naming the file.
pub fn colmap_txt(data: &[u8]) {
    use crate::data::colmap::{parse_cameras_text, parse_images_text};
    let text = String::from_utf8_lossy(data);
    let (ip, cp) = (Path::new("fuzz/images.txt"), Path::new("fuzz/cameras.txt"));
    match parse_images_text(&text, ip) {
        Ok(images) => images.iter().for_each(|i| {
            check_pose(&i.pose);
            assert!(!i.name.is_empty());
        }),
        Err(e) => assert!(e.to_string().starts_with("fuzz/images.txt"), "{e}"),
    }
    match parse_cameras_text(&text, cp) {
        Ok(cams) => cams.values().for_each(|c| {
            assert!(c.params.iter().all(|v| v.is_finite()));
        }),
        Err(e) => assert!(e.to_string().starts_with("fuzz/cameras.txt"), "{e}"),
    }
}

/// COLMAP's binary model parsers (`images.bin`, `cameras.bin`) on the same bytes: valid poses,
/// or errors naming the file and byte; never an allocation the file's size does not back.
pub fn colmap_bin(data: &[u8]) {
    use crate::data::colmap::{parse_cameras_bin, parse_images_bin};
    let (ip, cp) = (Path::new("fuzz/images.bin"), Path::new("fuzz/cameras.bin"));
    match parse_images_bin(data, ip) {
        Ok(images) => images.iter().for_each(|i| check_pose(&i.pose)),
        Err(e) => assert!(e.to_string().starts_with("fuzz/images.bin: byte "), "{e}"),
    }
    match parse_cameras_bin(data, cp) {
        Ok(cams) => cams.values().for_each(|c| {
            assert!(c.params.iter().all(|v| v.is_finite()));
        }),
        Err(e) => assert!(e.to_string().starts_with("fuzz/cameras.bin: byte "), "{e}"),
    }
}
