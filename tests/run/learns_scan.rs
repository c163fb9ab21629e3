//! Training must beat the constant mean-pose predictor on held-out recordings of a scanned
//! room: a small version of the main job's built-in scene, a few epochs, in CI time (release);
//! and must come within a margin of the medians a measured run reached.

use crate::common::scratch;

use lieposenet::baseline::Baseline;
use lieposenet::data::{render_scene, SynthConfig};
use lieposenet::run::{TrainConfig, Trainer};

#[test]
fn training_beats_the_constant_predictor_on_held_out_sequences() {
    let dir = scratch::dir("learns", "scan");
    // The built-in scan at 64×48: 4 training recordings of 80 frames, 2 test recordings of 40.
    let scene = SynthConfig {
        width: 64,
        height: 48,
        frames_per_sequence: 80,
        test_frames_per_sequence: Some(40),
        supersample: 1,
        ..SynthConfig::room_scan()
    };
    render_scene(&dir.join("scene"), &scene).unwrap();
    let cfg = TrainConfig {
        data: dir.join("scene"),
        loss: "lie-l1".parse::<lieposenet::loss::LossKind>().unwrap(),
        arch: lieposenet::model::Arch::ResNet18,
        hidden: 256,
        epochs: 5,
        batch: 16,
        lr: 1e-3,
        size: 32,
        seed: 1,
        out: dir.join("run"),
        ..TrainConfig::default()
    };
    let mut t = Trainer::new(cfg, false).unwrap();
    let bl: Baseline = t.baseline.clone();
    t.run(false, |m| {
        eprintln!(
            "epoch {}: {:.3} m {:.2}°",
            m.epoch, m.median_t_m, m.median_r_deg
        )
    })
    .unwrap();
    let last = t.history.last().unwrap();
    eprintln!(
        "constant {:.3} m {:.2}°, {:.0} % of test frames near a training frame",
        bl.median_t_m,
        bl.median_r_deg,
        100.0 * bl.share_near
    );
    // The test recordings are separate from the training ones.
    let train_seqs: Vec<u32> = t.train.samples().iter().map(|s| s.seq).collect();
    assert!(t
        .test
        .samples()
        .iter()
        .all(|s| !train_seqs.contains(&s.seq)));
    assert!(bl.share_near > 0.8, "scene too hard: {}", bl.share_near);
    // The constant predictor needs no training: its medians depend on the rendered scene
    // alone (measured: 0.688 m, 28.91°); 2 % either way allows for rounding, not a new scene.
    assert!(
        (bl.median_t_m - 0.688).abs() < 0.014 && (bl.median_r_deg - 28.91).abs() < 0.58,
        "the constant predictor's medians moved: {:.3} m {:.2}°",
        bl.median_t_m,
        bl.median_r_deg
    );
    assert!(
        last.median_t_m < 0.8 * bl.median_t_m && last.median_r_deg < 0.8 * bl.median_r_deg,
        "no better than the constant predictor: {:.3} m {:.2}° vs {:.3} m {:.2}°",
        last.median_t_m,
        last.median_r_deg,
        bl.median_t_m,
        bl.median_r_deg
    );
    // Measured on AVX-512 (2 cores): 0.757 m 21.95°, 0.330 m 15.46°, 0.306 m 11.67°,
    // 0.363 m 9.43°, 0.286 m 10.60° after epochs 1–5. The bounds are 1.5× the last epoch's (the
    // epochs' own swing is about 0.08 m and 2°), well inside 0.8× the constant's (0.55 m, 23°):
    // a run that learns half as well fails.
    assert!(
        last.median_t_m < 0.43 && last.median_r_deg < 16.0,
        "learned less than a measured run (0.286 m 10.60°): {:.3} m {:.2}°",
        last.median_t_m,
        last.median_r_deg
    );
    let _ = std::fs::remove_dir_all(&dir);
}
