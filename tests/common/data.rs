//! Tiny 7-Scenes style scenes on disk, for the data tests.

use std::path::Path;

use lieposenet::Pose;

/// 7-Scenes style text of a pose.
pub fn pose_text(p: &Pose) -> String {
    lieposenet::data::synth::pose_text(p)
}

/// A pose with a rotation about a tilted axis, distinct for each `k`.
pub fn test_pose(k: usize) -> Pose {
    let a = 0.1 + 0.05 * k as f64;
    let axis: [f64; 3] = [0.3, -0.5, 0.81];
    let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    let (s, c) = (a / 2.0).sin_cos();
    Pose {
        t: [0.1 * k as f64, -0.2, 1.0 + 0.01 * k as f64],
        q: [c, s * axis[0] / n, s * axis[1] / n, s * axis[2] / n],
    }
}

/// Writes `frame-NNNNNN.color.png` (a w×h image whose colour encodes `k`) and its pose.
pub fn write_frame(seq_dir: &Path, frame: u32, k: usize, w: u32, h: u32) -> Pose {
    std::fs::create_dir_all(seq_dir).unwrap();
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (k * 10 % 256) as u8,
            (x * 255 / w.max(1)) as u8,
            (y * 255 / h.max(1)) as u8,
        ])
    });
    img.save(seq_dir.join(format!("frame-{frame:06}.color.png")))
        .unwrap();
    let p = test_pose(k);
    std::fs::write(
        seq_dir.join(format!("frame-{frame:06}.pose.txt")),
        pose_text(&p),
    )
    .unwrap();
    p
}

/// A small scene: `seqs` = [(sequence number, frames)], train = sequences listed in TrainSplit.
pub fn write_scene(dir: &Path, seqs: &[(u32, u32)], train: &[u32], test: &[u32], w: u32, h: u32) {
    let mut k = 0;
    for &(s, n) in seqs {
        for f in 0..n {
            write_frame(&dir.join(format!("seq-{s:02}")), f, k, w, h);
            k += 1;
        }
    }
    let list = |v: &[u32]| {
        v.iter()
            .map(|s| format!("sequence{s}\n"))
            .collect::<String>()
    };
    std::fs::write(dir.join("TrainSplit.txt"), list(train)).unwrap();
    std::fs::write(dir.join("TestSplit.txt"), list(test)).unwrap();
}

pub fn assert_pose_close(a: &Pose, b: &Pose, tol: f64) {
    for i in 0..3 {
        assert!((a.t[i] - b.t[i]).abs() <= tol, "{a:?} vs {b:?}");
    }
    // q and −q are the same rotation: compare with b's sign matched to a's.
    let dot: f64 = (0..4).map(|i| a.q[i] * b.q[i]).sum();
    let s = if dot < 0.0 { -1.0 } else { 1.0 };
    for i in 0..4 {
        assert!((a.q[i] - s * b.q[i]).abs() <= tol, "{a:?} vs {b:?}");
    }
}

/// Renders a tiny synthetic scene (32×24, two training recordings and one test recording of
/// `frames` frames, no supersampling) into `dir` in `how`'s layout; returns `dir`.
pub fn tiny_scene_as(
    dir: &Path,
    frames: usize,
    how: lieposenet::data::SynthOutput,
) -> std::path::PathBuf {
    let cfg = lieposenet::data::SynthConfig {
        width: 32,
        height: 24,
        train_sequences: 2,
        test_sequences: 1,
        frames_per_sequence: frames,
        supersample: 1,
        write_depth: false,
        ..lieposenet::data::SynthConfig::default()
    };
    lieposenet::data::render_scene_as(dir, &cfg, &how).unwrap();
    dir.to_path_buf()
}

/// The scene `tiny_scene_as` writes, in each layout: `(name, how)`.
pub fn all_layouts(jpeg: Option<u8>) -> Vec<(&'static str, lieposenet::data::SynthOutput)> {
    use lieposenet::data::{DataFormat, SynthOutput};
    let how = |format, colmap_binary| SynthOutput {
        format,
        jpeg_quality: jpeg,
        colmap_binary,
    };
    vec![
        ("7scenes", how(DataFormat::SevenScenes, false)),
        ("cambridge", how(DataFormat::Cambridge, false)),
        ("colmap-text", how(DataFormat::Colmap, false)),
        ("colmap-bin", how(DataFormat::Colmap, true)),
    ]
}
