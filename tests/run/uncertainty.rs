//! Uncertainty metrics on synthetic outputs with a known Σ: χ² quantiles, coverage, the
//! over-confidence verdict, the maximum-likelihood calibration, Spearman, sparsification, AUSE,
//! and the feature-novelty term of the predictive Σ.

use lieposenet::data::holdout_split;
use lieposenet::data::Sample;
use lieposenet::pose::Pose;
use lieposenet::uncertainty::{
    ause, by_recording, chi2_cdf, chi2_quantile, coverage, recordings_markdown, region_cdf,
    region_quantile, sparsification, spearman, verdict, with_novelty, Calibration, FeatureNovelty,
    Frame, Summary, Verdict, KEPT, LEVELS, NOVELTY_BANK_MAX, NOVELTY_KERNEL,
};
use nalgebra::{Matrix6, Vector6};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

#[test]
fn chi2_quantiles_match_tables() {
    // R: qchisq(c(.5, .9, .99), 6) and qchisq(c(.5, .9, .99), 3).
    let ps = [0.5, 0.9, 0.99];
    for (k, quantiles) in [
        (6, [5.348_120_627, 10.644_640_68, 16.811_893_83]),
        (3, [2.365_973_884, 6.251_388_631, 11.344_866_73]),
    ] {
        for (p, want) in ps.into_iter().zip(quantiles) {
            let got = chi2_quantile(p, k);
            assert!(
                (got - want).abs() < 1e-7,
                "χ²_{k}({p}) = {got}, want {want}"
            );
        }
    }
    // Closed forms: χ²₂ CDF is 1 − e^{−x/2}; χ²₆ is 1 − e^{−y}(1 + y + y²/2), y = x/2.
    for x in [0.01, 0.5, 3.0, 9.0, 40.0] {
        let y: f64 = x / 2.0;
        assert!((chi2_cdf(x, 2) - (1.0 - (-y).exp())).abs() < 1e-13);
        let c6 = 1.0 - (-y).exp() * (1.0 + y + y * y / 2.0);
        assert!((chi2_cdf(x, 6) - c6).abs() < 1e-13, "x {x}");
    }
    for &p in &LEVELS {
        for k in [3, 6] {
            assert!((chi2_cdf(chi2_quantile(p, k), k) - p).abs() < 1e-10);
        }
    }
}

#[test]
fn student_t_regions_match_tables() {
    // SciPy 1.x: k * scipy.stats.f.ppf(p, k, nu), and f.cdf(7 / k, k, nu) for P(d² ≤ 7).
    let quantiles = [
        (3, 4.0, 0.683, 4.885_461_022_932_038),
        (3, 12.0, 0.954, 10.809_333_276_899_824),
        (3, 30.0, 0.5, 2.420_660_624_784_999_5),
        (6, 12.0, 0.5, 5.660_537_119_442_435),
        (6, 12.0, 0.683, 7.974_462_512_178_7),
        (6, 12.0, 0.954, 18.482_329_500_547_216),
        (6, 30.0, 0.99, 20.840_859_652_002_77),
        (6, 4.0, 0.99, 91.241_189_166_945_13),
    ];
    for (k, nu, p, want) in quantiles {
        let got = region_quantile(p, k, Some(nu));
        assert!(
            ((got - want) / want).abs() < 1e-9,
            "k {k}, ν {nu}, p {p}: {got}, want {want}"
        );
    }
    let cdfs = [
        (3, 4.0, 0.784_538_513_974_201_6),
        (3, 12.0, 0.874_366_844_595_877_5),
        (6, 12.0, 0.615_314_349_749_349_6),
        (6, 30.0, 0.650_022_013_179_788_1),
    ];
    for (k, nu, want) in cdfs {
        let got = region_cdf(7.0, k, Some(nu));
        assert!(
            (got - want).abs() < 1e-12,
            "k {k}, ν {nu}: {got}, want {want}"
        );
    }
    // Without degrees of freedom the regions are χ²'s, and a t with very many tends to them.
    for &p in &LEVELS {
        for k in [3, 6] {
            assert_eq!(region_quantile(p, k, None), chi2_quantile(p, k));
            let far = region_quantile(p, k, Some(1e7));
            assert!(((far - chi2_quantile(p, k)) / far).abs() < 1e-5, "{p} {k}");
        }
    }
}

/// A fixed, strongly correlated SPD Σ with translation and rotation parts of different scales.
fn known_sigma(rng: &mut StdRng) -> Matrix6<f64> {
    let a = Matrix6::from_fn(|_, _| rng.gen_range(-1.0..1.0));
    let d = Matrix6::from_diagonal(&Vector6::new(0.3, 0.2, 0.5, 0.05, 0.08, 0.03));
    d * (a * a.transpose() + Matrix6::identity() * 0.2) * d
}

/// `n` frames with δ ~ N(0, scale·DΣD scaled per block) and predicted Σ.
fn frames(n: usize, s_rho: f64, s_phi: f64, seed: u64) -> Vec<Frame> {
    let mut rng = StdRng::seed_from_u64(seed);
    let sigma = known_sigma(&mut rng);
    let d = Matrix6::from_diagonal(&Vector6::new(
        s_rho.sqrt(),
        s_rho.sqrt(),
        s_rho.sqrt(),
        s_phi.sqrt(),
        s_phi.sqrt(),
        s_phi.sqrt(),
    ));
    let l = (d * sigma * d).cholesky().unwrap().l();
    (0..n)
        .map(|_| {
            let z = Vector6::from_fn(|_, _| rng.sample::<f64, _>(StandardNormal));
            error_frame(l * z, sigma)
        })
        .collect()
}

/// A frame with error δ and covariance Σ, its errors δ's norms (the pose is not used).
pub(crate) fn error_frame(delta: Vector6<f64>, sigma: Matrix6<f64>) -> Frame {
    Frame {
        scene: "s".into(),
        delta,
        sigma,
        t_err: delta.fixed_rows::<3>(0).norm(),
        r_err: delta.fixed_rows::<3>(3).norm().to_degrees(),
        pred: Pose::IDENTITY,
    }
}

/// `n` frames with δ multivariate Student-t with `nu` degrees of freedom and scale matrix Σ
/// scaled per block: the Gaussian frames' δ over √(w/ν), w ~ χ²_ν.
fn t_frames(n: usize, s_rho: f64, s_phi: f64, nu: usize, seed: u64) -> Vec<Frame> {
    let mut rng = StdRng::seed_from_u64(seed ^ 0x7d);
    frames(n, s_rho, s_phi, seed)
        .into_iter()
        .map(|mut f| {
            let w: f64 = (0..nu)
                .map(|_| rng.sample::<f64, _>(StandardNormal).powi(2))
                .sum();
            f.delta /= (w / nu as f64).sqrt();
            f.t_err = f.delta.fixed_rows::<3>(0).norm();
            f.r_err = f.delta.fixed_rows::<3>(3).norm().to_degrees();
            f
        })
        .collect()
}

/// Errors from a Student-t whose scale matrix is 4Σ: χ² regions misjudge them even after the
/// Gaussian fit, while the t fit with the right degrees of freedom recovers the factor 4 from
/// one half and its regions hold nominal shares of the other half, blocks included.
#[test]
fn student_t_fit_recovers_the_scale_and_its_regions_hold() {
    let (n, nu) = (6000, 5);
    let f = t_frames(n, 4.0, 4.0, nu, 31);
    let (fit_on, check) = f.split_at(n / 2);
    let g = Calibration::fit(fit_on).unwrap();
    let gauss: Vec<Frame> = check.iter().map(|f| g.apply_frame(f)).collect();
    let (full, _, _) = d2s(&gauss);
    assert_ne!(
        verdict(&coverage(&full, 6, &LEVELS, None), &LEVELS, check.len()),
        Verdict::Calibrated
    );
    let c = Calibration::fit_with(fit_on, Some(nu as f64)).unwrap();
    assert_eq!((c.dof, c.frames), (Some(nu as f64), n / 2));
    assert!((c.scale_rho / 4.0 - 1.0).abs() < 0.08, "{c:?}");
    assert!((c.scale_phi / 4.0 - 1.0).abs() < 0.08, "{c:?}");
    let fixed: Vec<Frame> = check.iter().map(|f| c.apply_frame(f)).collect();
    let (full, rho, phi) = d2s(&fixed);
    for (d2, k) in [(&full, 6), (&rho, 3), (&phi, 3)] {
        let cov = coverage(d2, k, &LEVELS, c.dof);
        for (&got, &p) in cov.iter().zip(&LEVELS) {
            let se = (p * (1.0 - p) / check.len() as f64).sqrt();
            assert!((got - p).abs() < 3.5 * se, "k {k}: {got} at {p}");
        }
    }
    // On Gaussian errors a t with very many degrees of freedom is the Gaussian fit.
    let f = frames(2000, 2.0, 0.5, 32);
    let (g, t) = (
        Calibration::fit(&f).unwrap(),
        Calibration::fit_with(&f, Some(1e8)).unwrap(),
    );
    assert!(
        (t.scale_rho / g.scale_rho - 1.0).abs() < 1e-5,
        "{g:?} {t:?}"
    );
    assert!(
        (t.scale_phi / g.scale_phi - 1.0).abs() < 1e-5,
        "{g:?} {t:?}"
    );
    assert!(Calibration::fit_with(&f, Some(0.0)).is_err());
    assert!(Calibration::fit_with(&f, Some(f64::NAN)).is_err());
}

fn d2s(f: &[Frame]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let m: Vec<_> = f.iter().map(Frame::mahalanobis).collect();
    (
        m.iter().map(|v| v.0).collect(),
        m.iter().map(|v| v.1).collect(),
        m.iter().map(|v| v.2).collect(),
    )
}

#[test]
fn samples_from_sigma_are_covered_at_nominal_rates() {
    let n = 4000;
    let f = frames(n, 1.0, 1.0, 11);
    let (full, rho, phi) = d2s(&f);
    for (d2, k) in [(&full, 6), (&rho, 3), (&phi, 3)] {
        let cov = coverage(d2, k, &LEVELS, None);
        for (&c, &p) in cov.iter().zip(&LEVELS) {
            let se = (p * (1.0 - p) / n as f64).sqrt();
            assert!(
                (c - p).abs() < 3.0 * se,
                "k {k}: coverage {c} at {p} (se {se})"
            );
        }
        assert_eq!(verdict(&cov, &LEVELS, n), Verdict::Calibrated);
    }
    let c = Calibration::fit(&f).unwrap();
    assert!(
        (c.scale_rho - 1.0).abs() < 0.06 && (c.scale_phi - 1.0).abs() < 0.06,
        "{c:?}"
    );
}

#[test]
fn four_times_wider_errors_are_over_confident_and_calibration_recovers_four() {
    let n = 3000;
    let f = frames(n, 4.0, 4.0, 12);
    let (full, _, _) = d2s(&f);
    let cov = coverage(&full, 6, &LEVELS, None);
    assert_eq!(verdict(&cov, &LEVELS, n), Verdict::OverConfident);
    // At 4Σ the nominal 50 % region holds P(χ²₆ ≤ 5.35/4).
    let want = chi2_cdf(chi2_quantile(0.5, 6) / 4.0, 6);
    assert!((cov[0] - want).abs() < 0.03, "{} vs {want}", cov[0]);

    // Fit on one half (the "held-out training frames"), check on the other.
    let (fit_on, check) = f.split_at(n / 2);
    let c = Calibration::fit(fit_on).unwrap();
    assert!((c.scale_rho / 4.0 - 1.0).abs() < 0.08, "{c:?}");
    assert!((c.scale_phi / 4.0 - 1.0).abs() < 0.08, "{c:?}");
    assert_eq!(c.frames, n / 2);
    let fixed: Vec<Frame> = check.iter().map(|f| c.apply_frame(f)).collect();
    let (full, _, _) = d2s(&fixed);
    let cov = coverage(&full, 6, &LEVELS, None);
    assert_eq!(
        verdict(&cov, &LEVELS, check.len()),
        Verdict::Calibrated,
        "{cov:?}"
    );
}

#[test]
fn per_block_scales_are_recovered_and_wide_sigma_is_under_confident() {
    // Several draws: the fit once stopped at the common scale when the blocks needed scales
    // 36× apart (seed 16), where Newton in log-scales meets an indefinite Hessian.
    for seed in 13..19 {
        let f = frames(4000, 9.0, 0.25, seed);
        let c = Calibration::fit(&f).unwrap();
        assert!((c.scale_rho / 9.0 - 1.0).abs() < 0.08, "seed {seed}: {c:?}");
        assert!(
            (c.scale_phi / 0.25 - 1.0).abs() < 0.08,
            "seed {seed}: {c:?}"
        );
    }
    // Σ 4× wider than the errors.
    let g = frames(2000, 0.25, 0.25, 14);
    let (full, _, _) = d2s(&g);
    assert_eq!(
        verdict(&coverage(&full, 6, &LEVELS, None), &LEVELS, g.len()),
        Verdict::UnderConfident
    );
    // Applying the calibration scales the blocks as DΣD.
    let s = [[1.0; 6]; 6];
    let c = Calibration {
        scale_rho: 4.0,
        scale_phi: 9.0,
        ..Calibration::identity()
    };
    let t = c.apply(&s);
    assert_eq!((t[0][1], t[0][4], t[4][0], t[5][5]), (4.0, 6.0, 6.0, 9.0));
}

/// The test-fitted diagnostic: errors 9× (ρ) and ¼× (φ) what Σ says, scored with a stored
/// calibration that leaves Σ as it is. The diagnostic finds the two factors from the frames'
/// own errors and its coverage is nominal, while the calibrated column stays over-confident;
/// without a calibration there is no diagnostic.
#[test]
fn test_fitted_diagnostic_finds_the_scales_the_errors_need() {
    let f = frames(3000, 9.0, 0.25, 16);
    let s = Summary::of("s", &f, Some(&f), (1.0, 1.0), None, None, None);
    let ((a, b), six) = s
        .test_fitted
        .clone()
        .expect("a calibrated summary has the diagnostic");
    assert!((a / 9.0 - 1.0).abs() < 0.08, "{a}");
    assert!((b / 0.25 - 1.0).abs() < 0.08, "{b}");
    let n = f.len() as f64;
    for (&c, &p) in six.iter().zip(&LEVELS) {
        assert!(
            (c - p).abs() < 4.0 * (p * (1.0 - p) / n).sqrt(),
            "{c} at {p}"
        );
    }
    assert_eq!(
        verdict(
            &s.coverage_calibrated.as_ref().unwrap()[0],
            &LEVELS,
            f.len()
        ),
        Verdict::OverConfident
    );
    let md = s.markdown();
    assert!(md.contains("Σ_ρρ × 9.") || md.contains("Σ_ρρ × 8."), "{md}");
    assert!(md.contains("not a calibration"), "{md}");
    let bare = Summary::of("s", &f, None, (1.0, 1.0), None, None, None);
    assert!(bare.test_fitted.is_none());
    assert!(!bare.markdown().contains("not a calibration"));
}

/// Per-recording rows: one recording's errors drawn from its Σ, another's from 9Σ; each row
/// counts its own frames, in recording order, and only the second falls short of nominal.
#[test]
fn per_recording_rows_find_the_recording_where_sigma_fails() {
    let good = frames(1500, 1.0, 1.0, 17);
    let bad = frames(500, 9.0, 9.0, 18);
    let all: Vec<Frame> = bad.iter().chain(&good).cloned().collect();
    let seqs: Vec<u32> = (0..all.len())
        .map(|i| if i < 500 { 8 } else { 6 })
        .collect();
    let rows = by_recording(&all, &seqs, None);
    assert_eq!(
        rows.iter().map(|r| (r.seq, r.frames)).collect::<Vec<_>>(),
        [(6, 1500), (8, 500)]
    );
    let n = 1500.0;
    for (&c, p) in rows[0].coverage.iter().zip([0.683, 0.954]) {
        assert!(
            (c - p).abs() < 4.0 * (p * (1.0 - p) / n).sqrt(),
            "{c} at {p}"
        );
    }
    // Under 9Σ the 68.3 % region holds P(χ²₆ ≤ 7.04/9).
    let want = chi2_cdf(chi2_quantile(0.683, 6) / 9.0, 6);
    assert!(
        (rows[1].coverage[0] - want).abs() < 0.05,
        "{:?} vs {want}",
        rows[1]
    );
    let mut t: Vec<f64> = good.iter().map(|f| f.t_err).collect();
    t.sort_by(f64::total_cmp);
    assert!((rows[0].median_t - 0.5 * (t[749] + t[750])).abs() < 1e-12);
    let md = recordings_markdown(&rows, true);
    assert!(
        md.contains("| seq-06 | 1500 |") && md.contains("| seq-08 | 500 |"),
        "{md}"
    );
    assert!(md.contains("calibrated Σ"), "{md}");
}

#[test]
fn calibration_needs_errors() {
    let mut f = frames(5, 1.0, 1.0, 15);
    f.iter_mut().for_each(|f| f.delta = Vector6::zeros());
    assert!(Calibration::fit(&f).is_err());
    assert!(Calibration::fit(&[]).is_err());
}

#[test]
fn spearman_on_hand_made_cases() {
    let x = [1.0, 2.0, 3.0, 4.0, 5.0];
    let cubes: Vec<f64> = x.iter().map(|v: &f64| v.powi(3)).collect();
    assert!((spearman(&x, &cubes) - 1.0).abs() < 1e-12);
    let rev: Vec<f64> = x.iter().map(|v| -v.exp()).collect();
    assert!((spearman(&x, &rev) + 1.0).abs() < 1e-12);
    // Ties take average ranks: x ranks [1, 2.5, 2.5, 4] against [1, 2, 3, 4]: 4.5/√(4.5·5).
    let r = spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]);
    assert!((r - 4.5 / (22.5f64).sqrt()).abs() < 1e-12, "{r}");
    // [1, 2, 3] against [2, 3, 1]: d = [−1, −1, 2], 1 − 6·6/(3·8) = −0.5.
    assert!((spearman(&[1.0, 2.0, 3.0], &[2.0, 3.0, 1.0]) + 0.5).abs() < 1e-12);
    assert!(spearman(&[1.0, 1.0], &[1.0, 2.0]).is_nan());
}

#[test]
fn sparsification_and_ause_on_hand_made_cases() {
    let err: Vec<f64> = (1..=10).map(f64::from).collect();
    // Uncertainty equal to the error: the curve is the oracle.
    let (c, o) = sparsification(&err, &err, &KEPT);
    assert_eq!(c, o);
    assert_eq!(ause(&c, &o, &KEPT), 0.0);
    assert_eq!(o, vec![5.5, 5.0, 4.5, 4.0, 3.5, 3.0, 2.5, 2.0, 1.5, 1.0]);
    // Reversed: keeping the m most certain keeps the m largest errors, median 10 − (m−1)/2,
    // so the gap to the oracle is 10 − m (m = 10 … 1): area 0.1·Σ(2k+1)/2, k = 0..8 = 4.05.
    let unc: Vec<f64> = err.iter().map(|e| -e).collect();
    let (c, o) = sparsification(&unc, &err, &KEPT);
    assert_eq!(c, vec![5.5, 6.0, 6.5, 7.0, 7.5, 8.0, 8.5, 9.0, 9.5, 10.0]);
    assert!((ause(&c, &o, &KEPT) - 4.05).abs() < 1e-12);
    // Uncertainty with no information (constant): flat curve at the overall median.
    let (c, _) = sparsification(&[1.0; 10], &err, &KEPT);
    assert_eq!(c[0], 5.5);
}

#[test]
fn frame_from_poses() {
    let pred = Pose {
        t: [0.0; 3],
        q: [1.0, 0.0, 0.0, 0.0],
    };
    let truth = Pose {
        t: [1.0, -2.0, 0.5],
        q: [1.0, 0.0, 0.0, 0.0],
    };
    let mut sigma = [[0.0; 6]; 6];
    (0..6).for_each(|i| sigma[i][i] = if i < 3 { 0.25 } else { 0.01 });
    let f = Frame::new("s", &pred, &sigma, &truth);
    assert!((f.delta - Vector6::new(1.0, -2.0, 0.5, 0.0, 0.0, 0.0)).norm() < 1e-12);
    let (d6, dr, dp) = f.mahalanobis();
    assert!((d6 - 5.25 / 0.25).abs() < 1e-9 && (dr - d6).abs() < 1e-9 && dp.abs() < 1e-12);
    assert!((f.t_err - 5.25f64.sqrt()).abs() < 1e-12 && f.r_err.abs() < 1e-9);
    let (st, sr) = f.spread();
    assert!((st - 0.75f64.sqrt()).abs() < 1e-12 && (sr - 0.03f64.sqrt()).abs() < 1e-12);
}

#[test]
fn holdout_keeps_the_last_frames_of_each_run_of_each_sequence() {
    let mk = |seq, frame| Sample {
        image: format!("seq-{seq}/frame-{frame}.png").into(),
        pose: Pose {
            t: [0.0; 3],
            q: [1.0, 0.0, 0.0, 0.0],
        },
        scene: "s".into(),
        seq,
        frame,
    };
    let samples: Vec<Sample> = (1..=2)
        .flat_map(|s| (0..10).map(move |f| (s, f)))
        .map(|(s, f)| mk(s, f))
        .chain([mk(3, 0)])
        .collect();
    let ids = |v: &[Sample]| -> Vec<(u32, u32)> { v.iter().map(|s| (s.seq, s.frame)).collect() };
    // One block: the end of each sequence (how runs saved before blocks were recorded split).
    let (train, held) = holdout_split(samples.clone(), 0.2, 1).unwrap();
    assert_eq!(ids(&held), vec![(1, 8), (1, 9), (2, 8), (2, 9)]);
    assert_eq!(train.len(), 17); // the one-frame sequence stays in training
                                 // Two blocks: the last frame of each half.
    let (train, held) = holdout_split(samples.clone(), 0.2, 2).unwrap();
    assert_eq!(ids(&held), vec![(1, 4), (1, 9), (2, 4), (2, 9)]);
    assert_eq!(train.len(), 17);
    // 30 % of 10 frames in two halves: 1 + 2 frames; the order of the samples is kept.
    let (train, held) = holdout_split(samples.clone(), 0.3, 2).unwrap();
    assert_eq!(
        ids(&held),
        vec![(1, 4), (1, 8), (1, 9), (2, 4), (2, 8), (2, 9)]
    );
    assert_eq!(
        ids(&train)[..7],
        [(1, 0), (1, 1), (1, 2), (1, 3), (1, 5), (1, 6), (1, 7)]
    );
    // More blocks than held-out frames: one frame per block, still never the whole sequence.
    let (_, held) = holdout_split(samples.clone(), 0.1, 4).unwrap();
    assert_eq!(ids(&held), vec![(1, 9), (2, 9)]);
    let (all, none) = holdout_split(samples.clone(), 0.0, 2).unwrap();
    assert_eq!((all.len(), none.len()), (21, 0));
    assert!(holdout_split(samples.clone(), 1.0, 2).is_err());
    assert!(holdout_split(samples, 0.2, 0).is_err());
}

#[test]
fn runs_saved_before_holdout_blocks_keep_their_split() {
    use lieposenet::data::{HOLDOUT_BLOCKS, HOLDOUT_BLOCKS_LEGACY};
    use lieposenet::run::TrainConfig;
    let new = TrainConfig::default();
    assert_eq!(new.calib_holdout_blocks, HOLDOUT_BLOCKS);
    // A configuration written before the field existed held out each sequence's end: reading
    // it back must give that split, or `--calibrate` would fit on frames the run trained on.
    let mut j = serde_json::to_value(&new).unwrap();
    j.as_object_mut().unwrap().remove("calib_holdout_blocks");
    let old: TrainConfig = serde_json::from_value(j).unwrap();
    assert_eq!(old.calib_holdout_blocks, HOLDOUT_BLOCKS_LEGACY);
    assert_eq!(HOLDOUT_BLOCKS_LEGACY, 1);
}

/// `baseline::novelty`: nearest same-scene training frame, metres and degrees each over the
/// scene's constant-predictor error; NaN where the scene has no training frame.
#[test]
fn novelty_is_the_scaled_distance_to_the_nearest_training_frame() {
    use lieposenet::baseline::novelty;
    use std::collections::BTreeMap;
    let at = |scene: &str, x: f64, yaw_deg: f64| {
        let h = yaw_deg.to_radians() / 2.0;
        Sample {
            image: "x.png".into(),
            pose: Pose {
                t: [x, 0.0, 0.0],
                q: [h.cos(), 0.0, 0.0, h.sin()],
            },
            scene: scene.into(),
            seq: 1,
            frame: 0,
        }
    };
    let train = vec![at("a", 0.0, 0.0), at("a", 1.0, 10.0), at("b", 5.0, 0.0)];
    let test = vec![
        at("a", 0.9, 14.0),
        at("a", -0.2, 0.0),
        at("b", 5.0, 30.0),
        at("c", 0.0, 0.0),
    ];
    let scale: BTreeMap<String, (f64, f64)> = [
        ("a".to_string(), (0.5, 20.0)),
        ("b".to_string(), (1.0, 10.0)),
    ]
    .into();
    let n = novelty(&train, &test, &scale);
    // Frame 0: to (1, 10°) 0.1/0.5 + 4/20 = 0.4; to the origin 0.9/0.5 + 14/20 = 2.5.
    assert!((n[0] - 0.4).abs() < 1e-9, "{}", n[0]);
    assert!((n[1] - 0.4).abs() < 1e-9, "{}", n[1]);
    // Scene b's only frame: 30° over 10°; scene a's frames are not candidates.
    assert!((n[2] - 3.0).abs() < 1e-9, "{}", n[2]);
    assert!(n[3].is_nan());
}

/// Block-bootstrap interval of Spearman's ρ: [1, 1] for a perfect ranking; for independent
/// values it straddles 0 with a width near the ±1.96/√n of the usual approximation (blocks of
/// independent frames change nothing there); the same seed repeats it; too few frames give NaN.
#[test]
fn spearman_interval_brackets_the_sampling_spread() {
    use lieposenet::uncertainty::spearman_interval;
    let x: Vec<f64> = (0..200).map(f64::from).collect();
    let y: Vec<f64> = x.iter().map(|v| 3.0 * v + 1.0).collect();
    assert_eq!(spearman_interval(&x, &y, 10, 500, 1), (1.0, 1.0));
    let mut rng = StdRng::seed_from_u64(3);
    let a: Vec<f64> = (0..200).map(|_| rng.gen::<f64>()).collect();
    let b: Vec<f64> = (0..200).map(|_| rng.gen::<f64>()).collect();
    let (lo, hi) = spearman_interval(&a, &b, 10, 1000, 1);
    let half = 1.96 / 200f64.sqrt();
    assert!(lo < 0.0 && hi > 0.0, "[{lo}, {hi}]");
    assert!(
        (hi - lo - 2.0 * half).abs() < 0.5 * half,
        "width {} vs {}",
        hi - lo,
        2.0 * half
    );
    assert_eq!(spearman_interval(&a, &b, 10, 1000, 1), (lo, hi));
    let (n0, n1) = spearman_interval(&a[..5], &b[..5], 10, 100, 1);
    assert!(n0.is_nan() && n1.is_nan());
}

/// The novelty term on hand-made features: ν is the mean distance to the k nearest bank rows
/// over the held-out frames' median of it, Σ̄ the held-out frames' mean Σ, and the predictive
/// Σ adds ν²Σ̄; it survives a checkpoint; a far frame gets the larger spread.
#[test]
fn feature_novelty_is_the_scaled_distance_to_the_nearest_training_features() {
    // Bank: points 0, 1, …, 9 on the first axis of a 3-D feature space.
    let train: Vec<Vec<f32>> = (0..10).map(|i| vec![i as f32, 0.0, 0.0]).collect();
    // Held-out frames at heights 1, 2, 3 above x = 0: with k = 1 raw scores 1, 2, 3, median 2.
    let held: Vec<Vec<f32>> = (1..=3).map(|h| vec![0.0, h as f32, 0.0]).collect();
    let s1 = Matrix6::<f64>::identity() * 0.01;
    let s2 = Matrix6::<f64>::identity() * 0.03;
    let sig = vec![s1, s2, s1 * 2.0];
    let nov = FeatureNovelty::fit(&train, &[], &held, &sig, 1).unwrap();
    assert_eq!(nov.meta.scale, 2.0);
    assert_eq!(nov.meta.held_frames, 3);
    assert!((nov.meta.sigma_bar[0][0] - 0.02).abs() < 1e-15);
    assert_eq!(nov.meta.sigma_bar[0][1], 0.0);
    // (4.5, 0, 4): nearest bank rows 4 and 5, both at √(0.25 + 16) = 4.031.
    let f = [4.5f32, 0.0, 4.0];
    let d = (0.25f64 + 16.0).sqrt();
    assert!((nov.raw_score(&f) - d).abs() < 1e-12);
    assert!((nov.nu(&f) - d / 2.0).abs() < 1e-12);
    let k2 = FeatureNovelty::fit(&train, &[], &held, &sig, 2).unwrap();
    // k = 2 averages the two nearest: 4.031 twice for f; held scores (1 + √2)/2 … median
    // (2 + √5)/2.
    assert!((k2.raw_score(&f) - d).abs() < 1e-12);
    assert!((k2.meta.scale - (2.0 + 5f64.sqrt()) / 2.0).abs() < 1e-12);
    let net = Matrix6::<f64>::identity() * 0.5;
    let tot = nov.add(&net, &f, &Pose::IDENTITY);
    let v = (d / 2.0).powi(2);
    for i in 0..6 {
        for j in 0..6 {
            let want = net[(i, j)] + v * nov.meta.sigma_bar[i][j];
            assert!((tot[(i, j)] - want).abs() < 1e-12, "({i}, {j})");
        }
    }
    // Frames: the one on the bank gets the network's Σ back, the far one a wider Σ.
    let fr = |s: Matrix6<f64>| Frame {
        scene: "s".into(),
        delta: Vector6::zeros(),
        sigma: s,
        t_err: 0.0,
        r_err: 0.0,
        pred: Pose::IDENTITY,
    };
    let out = with_novelty(
        &[fr(net), fr(net)],
        &[vec![3.0, 0.0, 0.0], vec![3.0, 6.0, 0.0]],
        &nov,
    );
    assert_eq!(out[0].sigma, net);
    assert!(out[1].spread().0 > out[0].spread().0 && out[1].spread().1 > out[0].spread().1);
    // Stored and read back through a checkpoint.
    let mut ck = lieposenet::io::Checkpoint {
        config: serde_json::json!({}),
        ..Default::default()
    };
    assert_eq!(FeatureNovelty::load(&ck).unwrap(), None);
    nov.store(&mut ck).unwrap();
    let back = lieposenet::io::Checkpoint::from_bytes(&ck.to_bytes().unwrap(), "test").unwrap();
    assert_eq!(FeatureNovelty::load(&back).unwrap(), Some(nov.clone()));
    // Refused: too few training frames for k, no held-out frames, feature sizes that differ.
    assert!(FeatureNovelty::fit(&train[..3], &[], &held, &sig, 5).is_err());
    assert!(FeatureNovelty::fit(&train, &[], &[], &[], 1).is_err());
    assert!(FeatureNovelty::fit(&train, &[], &[vec![0.0, 1.0]], &sig[..1], 1).is_err());
}

/// The neighbour term on hand-made frames: M is the mean outer product of `log(μ⁻¹X_j)` over
/// the k nearest bank frames' true poses X_j, so it is zero when they all sit at μ and grows
/// when they disagree; the poses are subsampled with the bank and survive a checkpoint, and a
/// bank without poses adds no M.
#[test]
fn neighbour_term_is_the_second_moment_of_the_nearest_frames_poses() {
    use lieposenet::lie::Se3;
    let train: Vec<Vec<f32>> = (0..6).map(|i| vec![i as f32, 0.0]).collect();
    // Frames 0-2 at the origin; 3-5 spread out (translations and rotations about z).
    let rz = |a: f64| [(a / 2.0).cos(), 0.0, 0.0, (a / 2.0).sin()];
    let at = |t: [f64; 3], q: [f64; 4]| Pose { t, q };
    let poses = vec![
        Pose::IDENTITY,
        Pose::IDENTITY,
        Pose::IDENTITY,
        at([1.0, 0.0, 0.0], rz(0.0)),
        at([0.0, -2.0, 0.0], rz(0.3)),
        at([0.5, 0.5, 0.5], rz(-0.2)),
    ];
    let held = vec![vec![0.0f32, 1.0], vec![0.0, 2.0]];
    let sig = vec![Matrix6::<f64>::identity() * 0.01; 2];
    let mut nov = FeatureNovelty::fit(&train, &poses, &held, &sig, 3).unwrap();
    assert!(nov.has_poses());
    assert_eq!(nov.meta.kernel, Some(NOVELTY_KERNEL));
    // A bank fitted before the kernel (no `kernel` in its metadata) keeps the plain moment of
    // its k nearest frames: that is checked here; the kernel in the next test.
    nov.meta.kernel = None;
    // Near frames 0-2, predicted at the origin: all three neighbours agree with μ.
    let m = nov.neighbour_moment(&[1.0, 0.0], &Pose::IDENTITY).unwrap();
    assert!(m.norm() < 1e-12, "{m}");
    // Near frames 3-5, predicted at pose 4: the moment of their three logs about it.
    let mu = poses[4];
    let m = nov.neighbour_moment(&[4.0, 0.1], &mu).unwrap();
    let inv = Se3::from_pose(&mu).inverse();
    let mut want = Matrix6::<f64>::zeros();
    for p in &poses[3..] {
        let e: Vector6<f64> = (inv * Se3::from_pose(p)).log();
        want += e * e.transpose() / 3.0;
    }
    assert!((m - want).norm() < 1e-12 * want.norm(), "{m} vs {want}");
    assert!(want[(0, 0)] > 0.1 && want[(5, 5)] > 0.01, "{want}");
    // The predictive Σ adds it to Σ_net + ν²Σ̄, and a checkpoint keeps it.
    let net = Matrix6::<f64>::identity() * 0.5;
    let f = [4.0f32, 0.1];
    let without = net + Matrix6::from_fn(|i, j| nov.nu(&f).powi(2) * nov.meta.sigma_bar[i][j]);
    let back = added_and_kept(&nov, &f, &mu, &want, 1e-12);
    assert_eq!(back.poses.len(), 6);
    assert_eq!(back.meta.kernel, None);
    // Metadata written before the field existed reads as no kernel.
    let mut meta = serde_json::to_value(nov.meta).unwrap();
    meta.as_object_mut().unwrap().remove("kernel");
    let meta: lieposenet::uncertainty::NoveltyMeta = serde_json::from_value(meta).unwrap();
    assert_eq!(meta, nov.meta);
    // A bank stored without poses (as before the term existed) adds no M.
    let old = FeatureNovelty::fit(&train, &[], &held, &sig, 3).unwrap();
    assert!(!old.has_poses() && old.neighbour_moment(&f, &mu).is_none());
    assert!((old.add(&net, &f, &mu) - without).norm() < 1e-15);
    // Refused: a pose count that does not match the frames.
    assert!(FeatureNovelty::fit(&train, &poses[..5], &held, &sig, 3).is_err());
    // Subsampled with the bank: row i keeps its own pose.
    let n = NOVELTY_BANK_MAX + 7;
    let big: Vec<Vec<f32>> = (0..n).map(|i| vec![i as f32]).collect();
    let bp: Vec<Pose> = (0..n).map(|i| at([i as f64, 0.0, 0.0], rz(0.0))).collect();
    let nb = FeatureNovelty::fit(&big, &bp, &[vec![-1.0]], &[Matrix6::identity()], 1).unwrap();
    assert_eq!(nb.poses.len(), NOVELTY_BANK_MAX);
    assert!(nb
        .poses
        .iter()
        .zip(nb.bank.iter())
        .all(|(p, b)| p.t[0] == f64::from(*b)));
}

/// The kernel neighbour term: every bank frame weighted by exp(−½((d − d_min)/h)²) in its
/// feature distance d, h = NOVELTY_KERNEL × the ν scale; frames as close as the nearest count
/// fully however many there are, far ones not at all, and it survives a checkpoint.
#[test]
fn kernel_neighbour_term_weighs_bank_frames_by_their_extra_feature_distance() {
    use lieposenet::lie::Se3;
    let rz = |a: f64| [(a / 2.0).cos(), 0.0, 0.0, (a / 2.0).sin()];
    // Bank: five frames at feature distance ~1 from the query, taken at five places, and three
    // far ones (feature distance 50) taken far away.
    let mut train: Vec<Vec<f32>> = Vec::new();
    let mut poses = Vec::new();
    for i in 0..5 {
        let a = i as f64 * 1.2566;
        train.push(vec![a.cos() as f32, a.sin() as f32, 0.0]);
        poses.push(Pose {
            t: [0.3 * i as f64, -0.1 * i as f64, 0.05],
            q: rz(0.1 * i as f64),
        });
    }
    for i in 0..3 {
        train.push(vec![0.0, 0.0, 50.0 + i as f32]);
        poses.push(Pose {
            t: [20.0, 0.0, i as f64],
            q: rz(2.0),
        });
    }
    let held = vec![
        vec![0.0f32, 0.0, 1.0],
        vec![0.0, 0.0, 2.0],
        vec![0.0, 0.0, 3.0],
    ];
    let sig = vec![Matrix6::<f64>::identity() * 0.01; 3];
    let nov = FeatureNovelty::fit(&train, &poses, &held, &sig, 3).unwrap();
    let h = NOVELTY_KERNEL * nov.meta.scale;
    assert!(h > 0.1, "{h}");
    let f = [0.1f32, 0.0, 0.0];
    let mu = Pose {
        t: [0.2, 0.0, 0.0],
        q: rz(0.05),
    };
    let m = nov.neighbour_moment(&f, &mu).unwrap();
    // The explicit weighted moment over the whole bank, in f64.
    let inv = Se3::from_pose(&mu).inverse();
    let d: Vec<f64> = train
        .iter()
        .map(|b| {
            b.iter()
                .zip(&f)
                .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect();
    let dmin = d.iter().cloned().fold(f64::INFINITY, f64::min);
    let w: Vec<f64> = d
        .iter()
        .map(|&v| (-0.5 * ((v - dmin) / h).powi(2)).exp())
        .collect();
    let ws: f64 = w.iter().sum();
    let mut want = Matrix6::<f64>::zeros();
    for (p, wi) in poses.iter().zip(&w) {
        let e: Vector6<f64> = (inv * Se3::from_pose(p)).log();
        want += e * e.transpose() * (wi / ws);
    }
    assert!((m - want).norm() < 1e-9 * want.norm(), "{m} vs {want}");
    // All five near frames count (more than k = 3 of them), the far ones do not.
    assert!(w[..5].iter().all(|&v| v > 0.05), "{w:?}");
    assert!(w[5..].iter().all(|&v| v == 0.0 || v < 1e-100), "{w:?}");
    assert!(want[(0, 0)] > 0.05 && want[(0, 0)] < 1.0, "{want}");
    // Every bank frame taken where μ is: no spread.
    let same = vec![mu; train.len()];
    let n0 = FeatureNovelty::fit(&train, &same, &held, &sig, 3).unwrap();
    assert!(n0.neighbour_moment(&f, &mu).unwrap().norm() < 1e-12);
    // Added to Σ_net + ν²Σ̄, and kept by a checkpoint (poses as f32).
    let back = added_and_kept(&nov, &f, &mu, &want, 1e-9 * want.norm());
    assert_eq!(back.meta.kernel, Some(NOVELTY_KERNEL));
}

/// Checks that `nov.add` is `Σ_net + ν²Σ̄ + want` (to `tol`) for a fixed Σ_net, and that the
/// bank read back from a checkpoint gives the same Σ (poses kept as f32: equal to 1e-6);
/// returns the bank read back.
fn added_and_kept(
    nov: &FeatureNovelty,
    f: &[f32],
    mu: &Pose,
    want: &Matrix6<f64>,
    tol: f64,
) -> FeatureNovelty {
    let net = Matrix6::<f64>::identity() * 0.5;
    let v = nov.nu(f).powi(2);
    let tot = nov.add(&net, f, mu);
    let without = net + Matrix6::from_fn(|i, j| v * nov.meta.sigma_bar[i][j]);
    assert!(
        (tot - without - want).norm() < tol,
        "{tot} vs {without} + {want}"
    );
    let mut ck = lieposenet::io::Checkpoint {
        config: serde_json::json!({}),
        ..Default::default()
    };
    nov.store(&mut ck).unwrap();
    let back = lieposenet::io::Checkpoint::from_bytes(&ck.to_bytes().unwrap(), "test").unwrap();
    let back = FeatureNovelty::load(&back).unwrap().unwrap();
    assert!((back.add(&net, f, mu) - tot).norm() < 1e-6 * tot.norm());
    back
}

/// More training frames than the bank keeps: evenly spaced ones, the first included.
#[test]
fn feature_novelty_bank_is_capped() {
    let n = NOVELTY_BANK_MAX + NOVELTY_BANK_MAX / 2;
    let train: Vec<Vec<f32>> = (0..n).map(|i| vec![i as f32]).collect();
    let held = vec![vec![-1.0f32]];
    let nov = FeatureNovelty::fit(&train, &[], &held, &[Matrix6::identity()], 1).unwrap();
    assert_eq!(nov.bank.len(), NOVELTY_BANK_MAX);
    assert_eq!(nov.bank[0], 0.0);
    assert_eq!(nov.bank[1], 1.0);
    assert_eq!(nov.bank[2], 3.0);
    assert_eq!(nov.meta.scale, 1.0);
}

/// Coverage intervals: over 40 sets of 200 frames drawn from their own Σ, each level's 95 %
/// interval holds the nominal level in at least 85 % of the sets (70 % at 99 %), and it narrows as frames are
/// added; four-times-wider errors give intervals below the level.
#[test]
fn coverage_intervals_hold_the_nominal_level_for_a_calibrated_sigma() {
    use lieposenet::uncertainty::coverage_intervals;
    let sets = 40;
    let mut held = [0usize; 5];
    let mut width = [0.0f64; 5];
    for k in 0..sets {
        let iv = coverage_intervals(&frames(200, 1.0, 1.0, 100 + k), &LEVELS, None);
        for (i, (&p, &(lo, hi))) in LEVELS.iter().zip(&iv).enumerate() {
            held[i] += usize::from(lo <= p && p <= hi);
            width[i] += (hi - lo) / sets as f64;
        }
    }
    eprintln!("sets holding the level: {held:?} of {sets}");
    for (i, &p) in LEVELS.iter().enumerate() {
        // At 99 % the 200 frames hold two misses on average: the percentile bootstrap of so
        // skewed a count is known to come out too narrow, so its bar is lower.
        let bar = if p > 0.98 { 70 } else { 85 };
        assert!(
            held[i] * 100 >= bar * sets as usize,
            "{p}: held in {} of {sets}",
            held[i]
        );
    }
    let big = coverage_intervals(&frames(3200, 1.0, 1.0, 21), &LEVELS, None);
    for (i, &(lo, hi)) in big.iter().enumerate() {
        assert!(
            hi - lo < 0.5 * width[i],
            "{}: {hi}-{lo} vs {}",
            LEVELS[i],
            width[i]
        );
    }
    let wide = coverage_intervals(&frames(400, 4.0, 4.0, 22), &LEVELS, None);
    for (&p, &(_, hi)) in LEVELS.iter().zip(&wide).take(4) {
        assert!(hi < p, "over-confident Σ: {p} not above [.., {hi}]");
    }
}
