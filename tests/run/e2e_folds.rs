//! `train --calibrate-folds`: fold runs that leave out whole recordings, a final run on every
//! recording, and a calibration fitted on each training recording exactly once, scored by the
//! fold model that never saw it.

use crate::cli::{ok, run};
use crate::common::scratch;

use lieposenet::io::Checkpoint;
use lieposenet::uncertainty::{Calibration, FoldSigma, CHECKPOINT_KEY};
use std::path::Path;

fn config(run: &Path) -> serde_json::Value {
    Checkpoint::load(&run.join("checkpoint.safetensors"))
        .unwrap()
        .config
}

#[test]
fn folds_leave_out_whole_recordings_and_calibrate_the_final_run() {
    let d = scratch::dir("folds", "flow");
    ok(&run(
        &[
            "synth",
            "--out",
            "scene",
            "--width",
            "48",
            "--height",
            "36",
            "--frames",
            "6",
            "--train-seqs",
            "4",
            "--test-seqs",
            "1",
        ],
        &d,
    ));
    let train = [
        "train",
        "--data",
        "scene",
        "--arch",
        "resnet18",
        "--hidden",
        "32",
        "--size",
        "32",
        "--batch",
        "8",
        "--epochs",
        "1",
        "--out",
        "runs/f",
        "--quiet",
        "--calibrate-folds",
        "2",
    ];
    let out = ok(&run(&train, &d));
    assert!(
        out.contains("== fold 1/2: without recordings scene/1, scene/3"),
        "{out}"
    );
    assert!(
        out.contains("== fold 2/2: without recordings scene/2, scene/4"),
        "{out}"
    );
    assert!(
        out.contains("calibration on 24 frames of held-out recordings"),
        "{out}"
    );
    assert!(out.contains("time: 2 fold runs"), "{out}");
    // And how each fold does under the other fold's scales alone.
    assert!(
        out.contains("Each fold's recordings scored with the weights and scales fitted on the other folds alone")
            && out.contains("fold 2: "),
        "{out}"
    );
    // Each fold run's configuration names what it left out; the final run leaves out nothing.
    let ex = |r: &str| config(&d.join(r))["exclude_recordings"].clone();
    assert_eq!(
        ex("runs/f/folds/fold-1"),
        serde_json::json!([["scene", 1], ["scene", 3]])
    );
    assert_eq!(
        ex("runs/f/folds/fold-2"),
        serde_json::json!([["scene", 2], ["scene", 4]])
    );
    assert!(ex("runs/f").is_null());
    // The calibration: every training frame once (4 × 6), from 2 folds, no test frame.
    let ck = Checkpoint::load(&d.join("runs/f/checkpoint.safetensors")).unwrap();
    let c: Calibration = serde_json::from_str(&ck.extra[CHECKPOINT_KEY]).unwrap();
    assert_eq!((c.frames, c.folds), (24, Some(2)));
    assert!(c.scale_rho > 0.0 && c.scale_phi > 0.0);
    // The choice between the three Σ, on the left-out folds: the kept one scored lowest.
    let nll = c.fold_nll.expect("the evidence of the choice is stored");
    let kind = FoldSigma::of(&c);
    let best = nll.iter().flatten().copied().fold(f64::INFINITY, f64::min);
    let at = FoldSigma::ALL.iter().position(|&k| k == kind).unwrap();
    assert_eq!(nll[at], Some(best), "{nll:?}");
    assert!(nll.iter().all(Option::is_some), "all five Σ tried: {nll:?}");
    assert_eq!(c.novelty_weights.is_some(), c.with_novelty);
    let kept = kind.describe();
    assert!(
        out.contains(&format!("held-out recordings chose {kept}")),
        "{out}"
    );
    // The final run's own bank is stored exactly when the novelty term is kept, or the
    // neighbour term (whose M it gives) with the image Σ.
    let bank = ck.novelty.iter().any(|(n, _)| n == "novelty.bank");
    assert_eq!(bank, c.with_novelty || (c.with_image && c.with_neighbours));
    let poses = ck.novelty.iter().any(|(n, _)| n == "novelty.poses");
    assert_eq!(poses, c.with_neighbours);
    let images = ck.novelty.iter().any(|(n, _)| n == "novelty.images");
    assert_eq!(images, c.with_image);
    // `eval --uncertainty` applies it and says where it came from and what it kept.
    let md = ok(&run(&["eval", "--uncertainty", "runs/f"], &d));
    assert!(
        md.contains("maximum likelihood on 24 frames of whole held-out recordings, each scored by one of 2 fold models"),
        "{md}"
    );
    assert!(
        md.contains(&format!("kept {kept} by its likelihood on left-out folds")),
        "{md}"
    );
    assert_eq!(
        md.contains(
            "over the median of the same distance between training frames of different recordings"
        ),
        c.with_novelty || c.with_image,
        "{md}"
    );
    // `eval --calibrate` on such a run fits again from its fold runs: the same calibration.
    ok(&run(
        &["eval", "--uncertainty", "--calibrate", "runs/f"],
        &d,
    ));
    let again = Checkpoint::load(&d.join("runs/f/checkpoint.safetensors")).unwrap();
    assert_eq!(again.extra[CHECKPOINT_KEY], ck.extra[CHECKPOINT_KEY]);
    // Without its fold runs a fold run cannot be refitted: the error names the folder, and the
    // stored calibration is untouched.
    let moved = d.join("fold-2-moved");
    std::fs::rename(d.join("runs/f/folds/fold-2"), &moved).unwrap();
    let o = run(&["eval", "--uncertainty", "--calibrate", "runs/f"], &d);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("folds: 1 fold run(s) found; refitting a `train --calibrate-folds` run"),
        "{err}"
    );
    let after = Checkpoint::load(&d.join("runs/f/checkpoint.safetensors")).unwrap();
    assert_eq!(after.extra[CHECKPOINT_KEY], ck.extra[CHECKPOINT_KEY]);
    std::fs::rename(&moved, d.join("runs/f/folds/fold-2")).unwrap();
    // `predict` gives each image the Σ `eval` scored: with ν exactly when the term is kept.
    let img = d.join("scene/seq-05/frame-000000.color.png");
    let p = ok(&run(
        &["predict", "--checkpoint", "runs/f", img.to_str().unwrap()],
        &d,
    ));
    assert_eq!(p.contains("feature_novelty"), c.with_novelty, "{p}");
    assert_eq!(p.contains("image_novelty"), c.with_image, "{p}");
    image_sigma_is_applied(&d, &img);
    // The final run is the run `train` makes without any hold-out: same epoch metrics.
    let mut plain = train[..train.len() - 2].to_vec();
    plain[14] = "runs/plain";
    ok(&run(&plain, &d));
    let m = |r: &str| -> serde_json::Value {
        let t = std::fs::read_to_string(d.join(r).join("metrics.json")).unwrap();
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        serde_json::json!(v["epochs"][0]["median_t_m"])
    };
    assert_eq!(m("runs/f"), m("runs/plain"));
}

#[test]
fn too_many_folds_for_the_recordings_is_refused() {
    let d = scratch::dir("folds", "few");
    ok(&run(
        &[
            "synth", "--out", "scene", "--width", "32", "--height", "24", "--frames", "3",
        ],
        &d,
    ));
    let o = run(
        &[
            "train",
            "--data",
            "scene",
            "--calibrate-folds",
            "3",
            "--out",
            "runs/x",
            "--quiet",
        ],
        &d,
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("scene scene has 2 training recording(s), fewer than the 3 folds"),
        "{err}"
    );
    let o = run(
        &[
            "train",
            "--data",
            "scene",
            "--loss",
            "logq",
            "--calibrate-folds",
            "2",
        ],
        &d,
    );
    assert!(String::from_utf8_lossy(&o.stderr).contains("lie-full"));
}

/// The image-novelty Σ with the neighbour term, `D(η) C D(η) + M`, stored on `file` (whose
/// image Σ gave `image_only` for `img`): `predict` adds the bank's M, which only widens Σ,
/// `eval` names it, and without the bank's poses the calibration is not applied. Leaves `file`
/// as it found it.
fn with_the_neighbour_term(d: &Path, img: &Path, file: &Path, image_only: &serde_json::Value) {
    use lieposenet::pose::Pose;
    use lieposenet::uncertainty::FeatureNovelty;
    let before = std::fs::read(file).unwrap();
    // A bank of 24 frames of 4 recordings: features (the net's 32 hidden units) and poses
    // spread over a few metres, so every image has look-alikes placed elsewhere.
    let feats: Vec<Vec<f32>> = (0..24)
        .map(|i| {
            (0..32)
                .map(|j| ((i * 7 + j * 3) % 11) as f32 * 0.1)
                .collect()
        })
        .collect();
    let recs: Vec<_> = (0..24).map(|i| ("scene".to_string(), 1 + i / 6)).collect();
    let poses: Vec<Pose> = (0..24)
        .map(|i| Pose {
            t: [f64::from(i) * 0.2, 1.0 - f64::from(i % 5) * 0.3, 0.5],
            ..Pose::IDENTITY
        })
        .collect();
    let sig = vec![nalgebra::Matrix6::<f64>::identity() * 0.01; 24];
    let nov = FeatureNovelty::fit_on_bank(&feats, &recs, &poses, &sig, 10, (1.0, 1.0)).unwrap();
    let mut ck = Checkpoint::load(file).unwrap();
    let mut cal: Calibration = serde_json::from_str(&ck.extra[CHECKPOINT_KEY]).unwrap();
    cal.with_neighbours = true;
    assert_eq!(FoldSigma::of(&cal), FoldSigma::ImageNeighbours);
    ck.extra
        .insert(CHECKPOINT_KEY.into(), serde_json::to_string(&cal).unwrap());
    nov.store(&mut ck).unwrap();
    ck.save(file).unwrap();
    let dir = file.parent().unwrap();
    let p = ok(&run(
        &[
            "predict",
            "--checkpoint",
            dir.to_str().unwrap(),
            img.to_str().unwrap(),
        ],
        d,
    ));
    let v: serde_json::Value = serde_json::from_str(&p).unwrap();
    let v = if v.is_array() { v[0].clone() } else { v };
    assert_eq!(v["image_novelty"], image_only["image_novelty"], "{p}");
    assert_eq!(v["covariance_calibrated"], serde_json::json!(true), "{p}");
    let at = |v: &serde_json::Value, i: usize| v["covariance_rho_phi"][i][i].as_f64().unwrap();
    // Σ' = S (D C D + M) S: M is a second moment, so no variance shrinks and some grow.
    assert!((0..6).all(|i| at(&v, i) >= at(image_only, i)), "{p}");
    assert!((0..3).any(|i| at(&v, i) > at(image_only, i) + 1e-6), "{p}");
    let md = ok(&run(&["eval", "--uncertainty", dir.to_str().unwrap()], d));
    assert!(
        md.contains("Σ = D(η) C D(η) + M, the network's Σ left out"),
        "{md}"
    );
    assert!(md.contains("its share of Σ fitted with C"), "{md}");
    assert!(!md.contains("fitted on a different Σ"), "{md}");
    // The bank without its poses gives no M: the calibration describes another Σ.
    let mut ck = Checkpoint::load(file).unwrap();
    let no_poses = FeatureNovelty::fit_on_bank(&feats, &recs, &[], &sig, 10, (1.0, 1.0)).unwrap();
    no_poses.store(&mut ck).unwrap();
    ck.save(file).unwrap();
    let p = ok(&run(
        &[
            "predict",
            "--checkpoint",
            dir.to_str().unwrap(),
            img.to_str().unwrap(),
        ],
        d,
    ));
    assert!(p.contains("\"covariance_calibrated\": false"), "{p}");
    let md = ok(&run(&["eval", "--uncertainty", dir.to_str().unwrap()], d));
    assert!(md.contains("fitted on a different Σ"), "{md}");
    std::fs::write(file, before).unwrap();
}

/// The image-novelty Σ stored as `train --calibrate-folds` stores it when kept (here by hand,
/// on a copy of the final run): `predict` gives the image its η and `D(η) C D(η)` scaled by
/// the calibration, and `eval --uncertainty` scores that Σ and says what it is.
fn image_sigma_is_applied(d: &Path, img: &Path) {
    use lieposenet::uncertainty::{descriptor, ImageNovelty};
    let load = |p: &Path| {
        lieposenet::data::transform::load_resized_with(
            p,
            Some(32),
            lieposenet::data::TransformConfig::default().dct_scaling,
        )
        .unwrap()
    };
    let mut thumbs = Vec::new();
    let mut recs = Vec::new();
    for q in 1..=4u32 {
        for f in 0..6 {
            let p = d.join(format!("scene/seq-{q:02}/frame-{f:06}.color.png"));
            thumbs.push(descriptor(&load(&p)));
            recs.push(("scene".to_string(), q));
        }
    }
    let c = nalgebra::Matrix6::<f64>::identity() * 0.01;
    let nov = ImageNovelty::fit_on_bank(&thumbs, &recs)
        .unwrap()
        .with_sigma((2.0, 1.0), &c);
    let dir = d.join("runs/img");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("checkpoint.safetensors");
    std::fs::copy(d.join("runs/f/checkpoint.safetensors"), &file).unwrap();
    let mut ck = Checkpoint::load(&file).unwrap();
    let mut cal: Calibration = serde_json::from_str(&ck.extra[CHECKPOINT_KEY]).unwrap();
    (cal.with_image, cal.with_novelty, cal.with_neighbours) = (true, false, false);
    (cal.scale_rho, cal.scale_phi, cal.novelty_weights) = (4.0, 1.0, None);
    ck.extra
        .insert(CHECKPOINT_KEY.into(), serde_json::to_string(&cal).unwrap());
    lieposenet::uncertainty::FeatureNovelty::remove(&mut ck);
    nov.store(&mut ck).unwrap();
    ck.save(&file).unwrap();
    let p = ok(&run(
        &["predict", "--checkpoint", "runs/img", img.to_str().unwrap()],
        d,
    ));
    let v: serde_json::Value = serde_json::from_str(&p).unwrap();
    let v = if v.is_array() { v[0].clone() } else { v };
    let eta = nov.eta(&descriptor(&load(img)));
    assert!(
        (v["image_novelty"].as_f64().unwrap() - eta).abs() < 1e-9,
        "{p}"
    );
    assert!(v.get("feature_novelty").is_none(), "{p}");
    let s = &v["covariance_rho_phi"];
    let e = eta.max(lieposenet::uncertainty::image::ETA_FLOOR);
    // Σ_ρρ = 4 × η² × 0.01, Σ_φφ = η × 0.01.
    assert!(
        (s[0][0].as_f64().unwrap() - 0.04 * e * e).abs() < 1e-9 * e * e,
        "{p}"
    );
    assert!(
        (s[4][4].as_f64().unwrap() - 0.01 * e).abs() < 1e-9 * e,
        "{p}"
    );
    let md = ok(&run(&["eval", "--uncertainty", "runs/img"], d));
    assert!(
        md.contains("Σ = D(η) C D(η), the network's Σ left out"),
        "{md}"
    );
    assert!(md.contains("diag(η^1.00·I₃, η^0.50·I₃)"), "{md}");
    assert!(!md.contains("fitted on a different Σ"), "{md}");
    with_the_neighbour_term(d, img, &file, &v);
    // Without its bank the calibration describes a Σ that is not there: not used.
    let mut ck = Checkpoint::load(&file).unwrap();
    ImageNovelty::remove(&mut ck);
    ck.save(&file).unwrap();
    let md = ok(&run(&["eval", "--uncertainty", "runs/img"], d));
    assert!(md.contains("fitted on a different Σ"), "{md}");
    let p = ok(&run(
        &["predict", "--checkpoint", "runs/img", img.to_str().unwrap()],
        d,
    ));
    assert!(
        p.contains("\"covariance_calibrated\": false") && !p.contains("image_novelty"),
        "{p}"
    );
}
