//! The Σ of `train --calibrate-folds`: the between-recordings novelty scale, the Gaussian
//! likelihood, and the choice between the network's Σ and the novelty term on left-out folds.

use crate::uncertainty::error_frame as frame;
use lieposenet::pose::Pose;
use lieposenet::uncertainty::folds::{choose, gaussian_nll, predictive};
use lieposenet::uncertainty::{FeatureNovelty, FoldScores, FoldSigma};
use nalgebra::{Matrix6, Vector6};

/// Deterministic standard normals (xorshift64*, Box–Muller).
pub(crate) struct Normal(pub(crate) u64);
impl Normal {
    pub(crate) fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    pub(crate) fn next(&mut self) -> f64 {
        let (u, v) = (self.uniform(), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
}

#[test]
fn the_novelty_scale_is_set_between_recordings_not_within_them() {
    // Three recordings of four identical frames each, at x = 0, 3 and 10: within a recording
    // every distance is 0; to the nearest other recording it is 3, 3 and 7.
    let at = |x: f32| vec![x, 0.0];
    let feats: Vec<Vec<f32>> = [0.0, 3.0, 10.0]
        .iter()
        .flat_map(|&x| std::iter::repeat_n(at(x), 4))
        .collect();
    let recs: Vec<(String, u32)> = (1..=3)
        .flat_map(|q| std::iter::repeat_n(("s".to_string(), q), 4))
        .collect();
    let sig = vec![Matrix6::<f64>::identity(); 12];
    let n = FeatureNovelty::fit_on_bank(&feats, &recs, &[], &sig, 2, (4.0, 9.0)).unwrap();
    assert!(n.meta.between_recordings);
    assert_eq!(n.meta.scale, 3.0);
    assert_eq!(n.meta.k, 2);
    // Σ̄ (the identity) weighted per block: ρ × 4, φ × 9, no cross terms.
    for i in 0..6 {
        for j in 0..6 {
            let want = match (i == j, i < 3) {
                (false, _) => 0.0,
                (true, true) => 4.0,
                (true, false) => 9.0,
            };
            assert_eq!(n.meta.sigma_bar[i][j], want, "({i}, {j})");
        }
    }
    // A frame at x = 6 lies 3 from its two nearest bank frames (at 3): ν = 1.
    assert_eq!(n.nu(&at(6.0)), 1.0);
    // k shrinks to the 8 frames of other recordings each frame has.
    let n = FeatureNovelty::fit_on_bank(&feats, &recs, &[], &sig, 10, (1.0, 1.0)).unwrap();
    assert_eq!(n.meta.k, 8);
    // One recording: no distance between recordings to set the scale on.
    let one = vec![("s".to_string(), 1); 12];
    let e = FeatureNovelty::fit_on_bank(&feats, &one, &[], &sig, 2, (1.0, 1.0)).unwrap_err();
    assert!(e.to_string().contains("at least two recordings"), "{e}");
    // Mismatched inputs name what is wrong.
    let e = FeatureNovelty::fit_on_bank(&feats, &recs[..11], &[], &sig, 2, (1.0, 1.0)).unwrap_err();
    assert!(e.to_string().contains("11 recordings"), "{e}");
}

#[test]
fn the_gaussian_likelihood_matches_its_closed_form() {
    // Σ = diag(s), δ: NLL = ½Σδ²/s + ½Σ ln s + 3 ln 2π.
    let s: Vector6<f64> = Vector6::new(0.5, 1.0, 2.0, 0.1, 0.2, 0.3);
    let d: Vector6<f64> = Vector6::new(0.3, -0.2, 1.0, 0.05, 0.0, -0.4);
    let want: f64 = (0..6)
        .map(|i| 0.5 * d[i] * d[i] / s[i] + 0.5 * s[i].ln())
        .sum::<f64>()
        + 3.0 * std::f64::consts::TAU.ln();
    let f = frame(d, Matrix6::from_diagonal(&s));
    let (nll, n) = gaussian_nll(&[f.clone(), f]);
    assert_eq!(n, 2);
    assert!((nll - 2.0 * want).abs() < 1e-12, "{nll} vs {}", 2.0 * want);
    // A Σ that is not positive definite is skipped, as the calibration fit skips it.
    let bad = frame(d, -Matrix6::identity());
    assert_eq!(gaussian_nll(&[bad]).1, 0);
}

/// Three folds of `n` frames: Σ_net = 0.01·I everywhere, ν uniform in [0, 3], and
/// δ ~ N(0, a·Σ_net + ν²·b·Σ̄) with Σ̄ = 0.01·I.
pub(crate) fn folds(n: usize, a: f64, b: f64, seed: u64) -> Vec<FoldScores> {
    let mut g = Normal(seed);
    let net = Matrix6::<f64>::identity() * 0.01;
    (0..3)
        .map(|_| {
            let mut frames = Vec::new();
            let mut nu = Vec::new();
            for _ in 0..n {
                let v = 3.0 * g.uniform();
                let sd = (0.01 * (a + v * v * b)).sqrt();
                let d = Vector6::from_fn(|_, _| sd * g.next());
                frames.push(frame(d, net));
                nu.push(v);
            }
            FoldScores {
                frames,
                nu,
                sigma_bar: net,
                m: Vec::new(),
                eta: Vec::new(),
            }
        })
        .collect()
}

#[test]
fn the_novelty_term_is_kept_when_held_out_errors_grow_with_novelty() {
    // True: Σ = 2·Σ_net + ν²·3·Σ̄. The novelty candidate is c(Σ_net + ν² w Σ̄): c = 2, w = 1.5.
    let f = folds(400, 2.0, 3.0, 7);
    let ch = choose(&f).unwrap();
    let c = ch.calibration;
    assert!(c.with_novelty, "{:?}", ch.candidates);
    assert_eq!(ch.sigma, FoldSigma::Novelty);
    let [net, nov, nb, img, img_m] = c.fold_nll.unwrap();
    assert!(nov.unwrap() < net.unwrap() - 0.1, "{:?}", ch.candidates);
    // Eight candidates (two Σ × four tails: no neighbour moments or image novelty given, so
    // neither of those Σ); the stored values are the best of each Σ.
    assert_eq!((ch.candidates.len(), nb, img, img_m), (8, None, None, None));
    let best = |s: FoldSigma| {
        ch.candidates
            .iter()
            .filter(|k| k.sigma == s)
            .map(|k| k.nll)
            .fold(f64::INFINITY, f64::min)
    };
    assert_eq!(
        [best(FoldSigma::Network), best(FoldSigma::Novelty)],
        [net.unwrap(), nov.unwrap()]
    );
    // Gaussian errors: no heavy tail chosen.
    assert!(c.dof.is_none_or(|v| v >= 16.0), "{:?}", ch.candidates);
    assert_eq!((c.frames, c.folds), (1200, Some(3)));
    let (wr, wp) = ch.weights.unwrap();
    assert_eq!(c.novelty_weights, Some((wr, wp)));
    for (got, want, what) in [
        (c.scale_rho, 2.0, "c_ρ"),
        (c.scale_phi, 2.0, "c_φ"),
        (wr, 1.5, "w_ρ"),
        (wp, 1.5, "w_φ"),
    ] {
        assert!((got / want - 1.0).abs() < 0.2, "{what}: {got} vs {want}");
    }
    // The frames it reports are the predictive Σ, calibrated: about nominal coverage.
    assert_eq!(ch.scored.len(), 1200);
    let q68 = 7.231; // χ²₆ quantile at 68.3 %
    let inside = ch
        .scored
        .iter()
        .filter(|f| f.mahalanobis().0 <= q68)
        .count() as f64
        / 1200.0;
    assert!((inside - 0.683).abs() < 0.04, "{inside}");
    // `predictive` adds ν² D_w Σ̄ D_w to each frame's Σ_net.
    let p = predictive(&f[0], Some((4.0, 9.0)), false);
    let v = f[0].nu[0];
    assert!((p[0].sigma[(0, 0)] - (0.01 + v * v * 0.04)).abs() < 1e-12);
    assert!((p[0].sigma[(5, 5)] - (0.01 + v * v * 0.09)).abs() < 1e-12);
}

#[test]
fn the_networks_sigma_alone_is_kept_when_novelty_says_nothing() {
    // δ ~ N(0, 2·Σ_net), ν unrelated to it.
    let f = folds(400, 2.0, 0.0, 11);
    let ch = choose(&f).unwrap();
    assert!(!ch.calibration.with_novelty, "{:?}", ch.candidates);
    assert!(ch.weights.is_none() && ch.calibration.novelty_weights.is_none());
    if ch.calibration.dof.is_none() {
        assert!((ch.calibration.scale_rho / 2.0 - 1.0).abs() < 0.1);
    }
    // One fold is not enough to leave one out.
    let e = choose(&f[..1]).unwrap_err();
    assert!(e.to_string().contains("at least two folds"), "{e}");
}

#[test]
fn a_heavy_tail_on_the_held_out_recordings_chooses_a_student_t() {
    // δ = z / √(χ²₄ / 4): a 6-D Student-t with 4 degrees of freedom and scale 2·Σ_net.
    let mut f = folds(400, 2.0, 0.0, 5);
    let mut g = Normal(99);
    for fold in &mut f {
        for fr in &mut fold.frames {
            let chi2: f64 = (0..4).map(|_| g.next().powi(2)).sum();
            fr.delta /= (chi2 / 4.0).sqrt();
        }
    }
    let ch = choose(&f).unwrap();
    assert_eq!(ch.calibration.dof, Some(4.0), "{:?}", ch.candidates);
    // Its likelihood beats the Gaussian's clearly.
    let of = |d: Option<f64>| {
        ch.candidates
            .iter()
            .find(|k| k.sigma == FoldSigma::Network && k.dof == d)
            .unwrap()
            .nll
    };
    assert!(of(Some(4.0)) < of(None) - 0.1, "{:?}", ch.candidates);
    // The t's scale matrix is fitted, not its covariance: about 2·Σ_net.
    assert!(
        (ch.calibration.scale_rho / 2.0 - 1.0).abs() < 0.15,
        "{:?}",
        ch.calibration
    );
    // The held-out line counts coverage in the t's own regions (χ²₆'s would give about 58 %).
    let line = lieposenet::report::uncertainty::fold_paragraph(&ch);
    let at = line.find("6-D coverage ").unwrap() + "6-D coverage ".len();
    let c68: f64 = line[at..].split(' ').next().unwrap().parse().unwrap();
    assert!((c68 - 68.3).abs() < 4.0, "{line}");
}

#[test]
fn the_student_t_likelihood_matches_its_closed_form() {
    // Σ = I, δ = 0: −ln p = 3 ln(νπ) + ln Γ(ν/2) − ln Γ((ν+6)/2); ν = 4: Γ(2) = 1, Γ(5) = 24.
    let f = frame(Vector6::zeros(), Matrix6::identity());
    let (v, n) = lieposenet::uncertainty::folds::nll(&[f], Some(4.0));
    let want = 3.0 * (4.0 * std::f64::consts::PI).ln() - 24f64.ln();
    assert_eq!(n, 1);
    assert!((v - want).abs() < 1e-10, "{v} vs {want}");
}

#[test]
fn the_neighbour_term_is_kept_when_errors_follow_the_look_alikes_spread() {
    // Each frame's M = u²·diag(0.04), u uniform in [0, 3]; δ ~ N(0, Σ_net + M); ν is noise.
    let mut f = folds(400, 1.0, 0.0, 21);
    let mut g = Normal(77);
    for fold in &mut f {
        fold.m = fold
            .frames
            .iter_mut()
            .map(|fr| {
                let u = 3.0 * g.uniform();
                let m = Matrix6::<f64>::identity() * (0.04 * u * u);
                let sd = (0.01 + 0.04 * u * u).sqrt();
                fr.delta = Vector6::from_fn(|_, _| sd * g.next());
                m
            })
            .collect();
    }
    let ch = choose(&f).unwrap();
    assert_eq!(ch.sigma, FoldSigma::Neighbours, "{:?}", ch.candidates);
    assert!(ch.calibration.with_novelty && ch.calibration.with_neighbours);
    assert_eq!(ch.candidates.len(), 12);
    // `predictive` adds M on top of the novelty term.
    let p = predictive(&f[0], Some((1.0, 1.0)), true);
    let v = f[0].nu[0];
    let want = 0.01 + v * v * 0.01 + f[0].m[0][(2, 2)];
    assert!((p[0].sigma[(2, 2)] - want).abs() < 1e-12);
    // A bank fitted with poses carries them and M's kernel.
    let feats: Vec<Vec<f32>> = (0..6).map(|i| vec![i as f32, 0.0]).collect();
    let recs: Vec<(String, u32)> = (0..6).map(|i| ("s".to_string(), i / 3)).collect();
    let poses = vec![
        Pose {
            t: [0.0; 3],
            q: [1.0, 0.0, 0.0, 0.0],
        };
        6
    ];
    let sig = vec![Matrix6::<f64>::identity(); 6];
    let n = FeatureNovelty::fit_on_bank(&feats, &recs, &poses, &sig, 2, (1.0, 1.0)).unwrap();
    assert!(n.has_poses() && n.meta.kernel.is_some());
    let e = FeatureNovelty::fit_on_bank(&feats, &recs, &poses[..5], &sig, 2, (1.0, 1.0));
    assert!(e
        .unwrap_err()
        .to_string()
        .contains("5 training poses for 6"));
}

#[test]
fn calibrations_stored_before_the_neighbour_candidate_still_load() {
    let mut c = lieposenet::uncertainty::Calibration::identity();
    c.folds = Some(3);
    c.fold_nll = Some([Some(-1.0), Some(-2.0), None, None, None]);
    let json = serde_json::to_string(&c).unwrap();
    let back: lieposenet::uncertainty::Calibration = serde_json::from_str(&json).unwrap();
    assert_eq!(back, c);
    // No image-novelty flag written when it is off, as in calibrations before it.
    assert!(!json.contains("with_image"), "{json}");
    // The pair an earlier build wrote (network, novelty), the three Σ of the build before
    // the image candidate and the four before the image Σ with M.
    for (written, want) in [
        ("[-1.0,-2.0]", [Some(-1.0), Some(-2.0), None, None, None]),
        (
            "[-1.0,-2.0,-3.0]",
            [Some(-1.0), Some(-2.0), Some(-3.0), None, None],
        ),
        (
            "[-1.0,-2.0,-3.0,-4.0]",
            [Some(-1.0), Some(-2.0), Some(-3.0), Some(-4.0), None],
        ),
    ] {
        let old = json.replace("[-1.0,-2.0,null,null,null]", written);
        assert_ne!(old, json);
        let back: lieposenet::uncertainty::Calibration = serde_json::from_str(&old).unwrap();
        assert_eq!(back.fold_nll, Some(want));
        assert!(!back.with_image);
    }
    let bad = json.replace("[-1.0,-2.0,null,null,null]", "[1.0,2.0,3.0,4.0,5.0,6.0]");
    let e = serde_json::from_str::<lieposenet::uncertainty::Calibration>(&bad).unwrap_err();
    assert!(e.to_string().contains("2 to 5 likelihoods"), "{e}");
}

/// The share of `frames` inside the 6-D region of probability `p` under `dof`.
fn inside(frames: &[lieposenet::uncertainty::Frame], p: f64, dof: Option<f64>) -> f64 {
    let d2: Vec<f64> = frames.iter().map(|f| f.mahalanobis().0).collect();
    lieposenet::uncertainty::coverage(&d2, 6, &[p], dof)[0]
}

#[test]
fn each_fold_is_scored_with_scales_from_the_other_folds_and_a_wider_fold_shows_it() {
    // Folds alike (δ ~ N(0, 2·Σ_net)): each fold, met with the other folds' scales, is about
    // nominal, and the report says every fold held.
    let f = folds(400, 2.0, 0.0, 11);
    let ch = choose(&f).unwrap();
    assert_eq!(ch.left_out_scored.len(), 3);
    assert!(ch.left_out_scored.iter().all(|s| s.len() == 400));
    let dof = ch.calibration.dof;
    for s in &ch.left_out_scored {
        let (c68, c95) = (inside(s, 0.683, dof), inside(s, 0.954, dof));
        assert!(
            (c68 - 0.683).abs() < 0.08 && (c95 - 0.954).abs() < 0.05,
            "{c68} {c95}"
        );
    }
    let line = lieposenet::report::uncertainty::fold_paragraph(&ch);
    assert!(line.contains("every fold within 0.1 of nominal"), "{line}");
    // Its scales are those fitted on the other two folds alone, not on all three (the
    // network's Σ is kept here, as in the test above on the same folds).
    assert_eq!(ch.sigma, FoldSigma::Network);
    {
        let others: Vec<_> = [&f[1], &f[2]]
            .iter()
            .flat_map(|x| predictive(x, None, false))
            .collect();
        let cal = lieposenet::uncertainty::Calibration::fit_with(&others, dof).unwrap();
        let want: Vec<f64> = predictive(&f[0], None, false)
            .iter()
            .map(|x| cal.apply_frame(x).mahalanobis().0)
            .collect();
        let got: Vec<f64> = ch.left_out_scored[0]
            .iter()
            .map(|x| x.mahalanobis().0)
            .collect();
        assert_eq!(got, want);
        let all = ch.scored[..400].iter().map(|x| x.mahalanobis().0);
        assert!(all.zip(&got).any(|(a, b)| a != *b));
    }

    // The third fold's errors twice as wide (its recordings harder than the others): met
    // with the scales of the first two it is far over-confident, and they, met with scales
    // that include it, far under-confident. The report gives the range a new set may see.
    let mut f = folds(400, 2.0, 0.0, 13);
    for fr in &mut f[2].frames {
        fr.delta *= 2.0;
    }
    let ch = choose(&f).unwrap();
    let dof = ch.calibration.dof;
    let c68: Vec<f64> = ch
        .left_out_scored
        .iter()
        .map(|s| inside(s, 0.683, dof))
        .collect();
    assert!(c68[2] < 0.35, "{c68:?}");
    assert!(c68[0] > 0.85 && c68[1] > 0.85, "{c68:?}");
    let line = lieposenet::report::uncertainty::fold_paragraph(&ch);
    assert!(
        line.contains("fold 3: ") && line.contains("expect the 68.3 % region to hold anywhere"),
        "{line}"
    );
}
