//! End to end, in release mode: train a small PoseNet on a tiny synthetic scene; errors fall;
//! training is deterministic; resuming from a checkpoint continues exactly.

use crate::common::scratch;

use lieposenet::run::{TrainConfig, Trainer};
use std::path::PathBuf;
use std::sync::OnceLock;

fn tmp(name: &str) -> PathBuf {
    scratch::dir("e2e", name)
}

/// One tiny scene shared by the tests: 64×48 images, 2×40 train and 40 test frames.
fn scene() -> &'static PathBuf {
    static S: OnceLock<PathBuf> = OnceLock::new();
    S.get_or_init(|| scratch::tiny_scene(tmp("scene"), 40))
}

fn config(out: PathBuf, loss: &str, epochs: usize) -> TrainConfig {
    TrainConfig {
        data: scene().clone(),
        loss: loss.parse().unwrap(),
        arch: lieposenet::model::Arch::ResNet18,
        hidden: 256,
        epochs,
        batch: 16,
        lr: 1e-3,
        size: 32,
        seed: 7,
        out,
        ..TrainConfig::default()
    }
}

#[test]
fn training_reduces_test_errors() {
    let mut t = Trainer::new(config(tmp("learn"), "lie-l1", 6), false).unwrap();
    let (t0, r0, _) = t.evaluate().unwrap();
    t.run(false, |_| {}).unwrap();
    let last = t.history.last().unwrap();
    eprintln!(
        "untrained {t0:.3} m {r0:.1}°  →  after {} epochs {:.3} m {:.1}°",
        last.epoch, last.median_t_m, last.median_r_deg
    );
    assert!(
        last.median_t_m < 0.6 * t0,
        "translation error did not fall: {t0} → {}",
        last.median_t_m
    );
    assert!(
        last.median_r_deg < 0.6 * r0,
        "rotation error did not fall: {r0} → {}",
        last.median_r_deg
    );
    // Metrics and checkpoint are on disk.
    for f in ["metrics.json", "metrics.csv", "checkpoint.safetensors"] {
        assert!(t.cfg.out.join(f).is_file(), "{f} missing");
    }
}

fn weights(t: &Trainer) -> Vec<(String, Vec<f32>)> {
    t.net
        .state_dict()
        .into_iter()
        .map(|(n, v)| (n, v.into_data()))
        .collect()
}

#[test]
fn same_seed_same_result_and_resume_continues_exactly() {
    // Two epochs straight through…
    let mut a = Trainer::new(config(tmp("a"), "lie-full", 2), false).unwrap();
    a.run(false, |_| {}).unwrap();
    // …the same again: bit-identical.
    let mut b = Trainer::new(config(tmp("b"), "lie-full", 2), false).unwrap();
    b.run(false, |_| {}).unwrap();
    assert!(weights(&a) == weights(&b), "same seed, different weights");
    assert_eq!(a.history[1].median_r_deg, b.history[1].median_r_deg);
    // One epoch, stop (drop everything, as a kill would), then resume to two.
    let dir = tmp("c");
    let mut c = Trainer::new(config(dir.clone(), "lie-full", 1), false).unwrap();
    c.run(false, |_| {}).unwrap();
    drop(c);
    let mut c = Trainer::new(config(dir, "lie-full", 2), true).unwrap();
    assert_eq!(
        c.epoch, 1,
        "resume should start after the checkpointed epoch"
    );
    c.run(false, |_| {}).unwrap();
    assert!(
        weights(&a) == weights(&c),
        "resumed run differs from the uninterrupted one"
    );
    assert_eq!(a.loss.params(), c.loss.params());
    assert_eq!(c.history.len(), 2);
}

/// `loss_lr` is the step of the loss's own parameters: under Adam each step moves a parameter
/// by at most about its learning rate, so after one epoch (5 steps) lie-full's floor has moved
/// by at most ~5·lr at the network's rate and visibly more at a 100× larger one.
#[test]
fn loss_lr_sets_the_step_of_the_loss_parameters() {
    let moved = |loss_lr: Option<f64>, name: &str| -> f64 {
        let mut cfg = config(tmp(name), "lie-full", 1);
        cfg.loss_lr = loss_lr;
        let mut t = Trainer::new(cfg, false).unwrap();
        let before = t.loss.params()[0].value.clone();
        t.run(false, |_| {}).unwrap();
        let after = &t.loss.params()[0].value;
        assert_eq!(t.loss.params()[0].name, "loss.base");
        before
            .iter()
            .zip(after)
            .map(|(a, b)| (a - b).abs() as f64)
            .fold(0.0, f64::max)
    };
    let lr = config(tmp("unused"), "lie-full", 1).lr;
    let same = moved(None, "llr-default");
    let fast = moved(Some(100.0 * lr), "llr-fast");
    eprintln!("floor moved by {same:.2e} at lr {lr}, {fast:.2e} at 100 lr");
    assert!(same > 0.0 && same <= 5.5 * lr, "{same}");
    assert!(
        fast > 20.0 * same && fast <= 5.5 * 100.0 * lr,
        "{fast} vs {same}"
    );
    let mut bad = config(tmp("llr-bad"), "lie-full", 1);
    bad.loss_lr = Some(0.0);
    let e = Trainer::new(bad, false)
        .err()
        .expect("loss_lr 0 must be refused");
    assert!(e.to_string().contains("--loss-lr"), "{e}");
}

/// `eval --uncertainty --calibrate` end to end on a lie-full run trained with a hold-out: the
/// scale is fitted on exactly the held-out frames (2 sequences × 8 of 40, two blocks each) and
/// stored in the checkpoint, `RUN/uncertainty.json` is written, and the constant predictor it
/// shows is the training log's (each scene's mean training pose, chordal mean rotation).
#[test]
fn eval_uncertainty_calibrates_on_the_held_out_frames() {
    use lieposenet::report::uncertainty as report_unc;
    use lieposenet::uncertainty::{self, Summary, SUMMARY_FILE};
    let out = tmp("unc");
    let mut cfg = config(out.clone(), "lie-full", 1);
    cfg.calib_holdout = 0.2;
    cfg.floor_init = Some(lieposenet::loss::FLOOR_INIT);
    let mut t = Trainer::new(cfg, false).unwrap();
    assert_eq!(t.train.len(), 64, "2 × 40 frames less 2 × 8 held out");
    t.run(false, |_| {}).unwrap();
    let (ct, cr) = (t.baseline.median_t_m, t.baseline.median_r_deg);
    drop(t);
    let md = report_unc::report(
        std::slice::from_ref(&out),
        &Default::default(),
        true,
        Some(12.0),
    )
    .unwrap();
    assert!(
        md.contains("maximum likelihood on 16 held-out training frames, δ as a Student-t with 12 degrees of freedom"),
        "{md}"
    );
    assert!(md.contains("6-D calibrated (t, 12 dof)"), "{md}");
    // The predictive Σ adds the feature-novelty term: the bank is the 64 kept frames, on the
    // 16 held-out frames' scale, and the calibration is fitted on that Σ.
    assert!(
        md.contains("10 nearest of 64 training frames over the median of 16 held-out frames"),
        "{md}"
    );
    assert!(md.contains("The network's Σ alone"), "{md}");
    // The per-recording table counts every test frame once.
    let per_rec: usize = md
        .lines()
        .filter(|l| l.starts_with("| seq-"))
        .map(|l| {
            l.split('|')
                .nth(2)
                .unwrap()
                .trim()
                .parse::<usize>()
                .unwrap()
        })
        .sum();
    assert!(md.contains("Per test recording (calibrated Σ)"), "{md}");
    assert_eq!(per_rec, 40, "{md}");
    // Every scored frame is exported, test and held-out, with a finite ν and the d² it scored.
    let csv = std::fs::read_to_string(out.join(uncertainty::FRAMES_FILE)).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 4 + 6 + 2 + 2 * 21 + 2, "{header:?}");
    assert_eq!(&header[header.len() - 2..], ["seq", "frame"]);
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(rows.iter().all(|r| r.len() == header.len()));
    let count = |s: &str| rows.iter().filter(|r| r[0] == s).count();
    assert_eq!((count("test"), count("held-out")), (40, 16));
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
    for r in &rows {
        let nu: f64 = r[col("nu")].parse().unwrap();
        let d2: f64 = r[col("d2")].parse().unwrap();
        assert!(
            nu.is_finite() && nu > 0.0 && d2.is_finite() && d2 >= 0.0,
            "{r:?}"
        );
    }
    // A later `eval --uncertainty` reads the stored term instead of recomputing it: same report.
    let again =
        report_unc::report(std::slice::from_ref(&out), &Default::default(), false, None).unwrap();
    assert_eq!(again, md);
    let r = lieposenet::run::restore(&out).unwrap();
    let c = r.calibration.expect("calibration stored in the checkpoint");
    assert_eq!(c.frames, 16);
    assert!(c.with_novelty);
    assert_eq!(c.dof, Some(12.0));
    let nov = r.novelty.expect("novelty term stored in the checkpoint");
    assert_eq!((nov.bank.len() / nov.dim, nov.dim), (64, 256));
    // With the bank frames' true poses, for the neighbour term M.
    assert_eq!(nov.poses.len(), 64);
    assert!(c.with_neighbours);
    assert!(md.contains("Predictive Σ = network's Σ + ν²·Σ̄ + M"), "{md}");
    assert_eq!(nov.meta.held_frames, 16);
    assert!(c.scale_rho.is_finite() && c.scale_rho > 0.0, "{c:?}");
    assert!(c.scale_phi.is_finite() && c.scale_phi > 0.0, "{c:?}");
    let all: Summary =
        serde_json::from_str(&std::fs::read_to_string(out.join(SUMMARY_FILE)).unwrap()).unwrap();
    assert_eq!(all.frames, 40);
    // The test rows' d² is the calibrated 6-D distance the report counted.
    let calibrated = {
        let mut r = lieposenet::run::restore(&out).unwrap();
        let test =
            lieposenet::data::load_split(scene(), &[], lieposenet::data::Split::Test).unwrap();
        let (net, feats) = report_unc::frames_of(&mut r, test).unwrap();
        c.calibrated(&net, &feats, r.novelty.as_ref())
    };
    let csv = std::fs::read_to_string(out.join(uncertainty::FRAMES_FILE)).unwrap();
    let d2: Vec<f64> = csv
        .lines()
        .skip(1)
        .filter(|l| l.starts_with("test,"))
        .map(|l| l.split(',').nth(11).unwrap().parse().unwrap())
        .collect();
    assert_eq!(d2.len(), 40);
    for (got, f) in d2.iter().zip(&calibrated) {
        let want = f.mahalanobis().0;
        assert!(
            (got - want).abs() <= 1e-9 * want.max(1.0),
            "d² {got} vs {want}"
        );
    }
    assert!(all.coverage_calibrated.is_some());
    assert!(all.spearman_network.is_some() && all.spearman_network_interval.is_some());
    // `predict` gives a test image the same calibrated predictive Σ that `eval` scored.
    let test = lieposenet::data::load_split(scene(), &[], lieposenet::data::Split::Test).unwrap();
    let mut r = lieposenet::run::restore(&out).unwrap();
    let (net, feats) = report_unc::frames_of(&mut r, test[..1].to_vec()).unwrap();
    let want = c.calibrated(&net, &feats, r.novelty.as_ref())[0].sigma;
    let j = lieposenet::run::predict_json(&out, &[test[0].image.clone()]).unwrap();
    let j = &j[0];
    assert!(j["feature_novelty"].as_f64().unwrap().is_finite(), "{j}");
    // The neighbour term's own 1σ: √tr M_ρρ (m) and √tr M_φφ (°) for this image's neighbours.
    let mm = nov
        .neighbour_moment(&feats[0], &net[0].pred)
        .expect("poses stored");
    let want_t = (mm[(0, 0)] + mm[(1, 1)] + mm[(2, 2)]).sqrt();
    let got_t = j["neighbour_spread_translation_m"].as_f64().unwrap();
    assert!(
        (got_t - want_t).abs() <= 1e-5 * want_t.max(1e-3),
        "{got_t} vs {want_t}"
    );
    assert!(
        j["neighbour_spread_rotation_deg"].as_f64().unwrap() >= 0.0,
        "{j}"
    );
    assert_eq!(j["covariance_calibrated"], true);
    assert!(j["uncertain_top_decile"].is_boolean(), "{j}");
    for a in 0..6 {
        for b in 0..6 {
            let got = j["covariance_rho_phi"][a][b].as_f64().unwrap();
            let w = want[(a, b)];
            assert!(
                (got - w).abs() <= 1e-5 * (w.abs() + want[(a, a)].abs()),
                "Σ[{a}][{b}]: predict {got}, eval {w}"
            );
        }
    }
    assert!(
        (all.constant.0 - ct).abs() < 1e-12 && (all.constant.1 - cr).abs() < 1e-9,
        "constant {:?} vs the training log's ({ct}, {cr})",
        all.constant
    );
    // A checkpoint calibrated before the neighbour term (bank without poses, calibration
    // fitted without M): `predict` keeps the Σ that calibration was fitted on, and `eval`
    // scores the current Σ, not applying the old scales, and says so.
    let file = out.join("checkpoint.safetensors");
    let mut ck = lieposenet::io::Checkpoint::load(&file).unwrap();
    ck.novelty.retain(|(n, _)| n != uncertainty::NOVELTY_POSES);
    let old = uncertainty::Calibration {
        with_neighbours: false,
        ..c
    };
    ck.extra.insert(
        uncertainty::CHECKPOINT_KEY.into(),
        serde_json::to_string(&old).unwrap(),
    );
    ck.save(&file).unwrap();
    let r = lieposenet::run::restore(&out).unwrap();
    let n = r.novelty.as_ref().unwrap();
    assert!(!n.has_poses());
    let (net, feats) = {
        let mut r = lieposenet::run::restore(&out).unwrap();
        report_unc::frames_of(&mut r, test[..1].to_vec()).unwrap()
    };
    let want = old.calibrated(&net, &feats, Some(n))[0].sigma;
    let j = lieposenet::run::predict_json(&out, &[test[0].image.clone()]).unwrap();
    let got = j[0]["covariance_rho_phi"][0][0].as_f64().unwrap();
    assert!(
        (got - want[(0, 0)]).abs() <= 1e-5 * want[(0, 0)],
        "{got} vs {}",
        want[(0, 0)]
    );
    let md_old =
        report_unc::report(std::slice::from_ref(&out), &Default::default(), false, None).unwrap();
    assert!(
        md_old.contains("The stored calibration was fitted on a different Σ"),
        "{md_old}"
    );
    assert!(md_old.contains("+ M"), "{md_old}");
}
