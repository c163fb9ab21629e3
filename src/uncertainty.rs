//! How far to trust a `lie-full` covariance: calibration against χ², ranking (Spearman),
//! sparsification and AUSE, and a maximum-likelihood scale fitted on held-out training frames.
//!
//! For one image with predicted mean μ, covariance Σ (order [ρ, φ]) and ground truth X:
//! `δ = log_SE3(μ⁻¹X)`, `d² = δᵀΣ⁻¹δ`. If the model is calibrated, δ ~ N(0, Σ) and d² ~ χ²₆, so
//! the share of frames with `d² ≤ χ²₆(p)` should be p; the 3×3 blocks Σ_ρρ, Σ_φφ with the
//! matching parts of δ give χ²₃.
//!
//! ## The variance floor
//! The loss uses `lv = logsumexp(p, base)`, variance `e^p + e^base`. Its gradient reaches the
//! network through `σ(p − base)` and the floor through `1 − σ(p − base)`. Started at the
//! reference's `base = −3` (σ ≥ 0.22 m / 0.22 rad ≈ 13°), the floor sits at the scale of the
//! errors themselves: training frames' residuals soon fall below it, the NLL keeps pushing the
//! variance down, and only the network's `p` can move fast, so it runs away below the floor
//! (measured on the built-in scene after 10 epochs: `p` ≈ −8.6 under a floor of −3.05). There
//! `σ(p − base)` ≈ e^{−5.6}: the network's own variances no longer receive gradient, Σ is the
//! floor for every frame, far too wide and unranked (Spearman −0.22 / −0.12). Under Adam the floor
//! moves at most about `lr` per step, so it cannot get out of the way in a few hundred steps.
//! Hence [`FLOOR_INIT`] = −9, below any error the network reaches: the network's variances carry
//! Σ from the first step, and on the built-in scene they rank the test errors in some runs
//! (Spearman ≥ 0.3 in translation and rotation in three of eight seeds, up to 0.60; README).
//! `--floor-init -3` gives the reference's start, `--loss-lr` the loss's parameters their own
//! Adam step.
//!
//! ## The novelty term
//! The network's Σ is learnt from the training frames' residuals and varies little between
//! test frames; most of a test frame's error comes from how far it lies from the training
//! frames. [`FeatureNovelty`] measures that in the features the network's last layer reads and
//! adds it to Σ, with the spread of the poses of the training frames whose features are
//! nearest (predictive `Σ = Σ_net + ν²·Σ̄ + M`, its docs say why that form). It needs the
//! held-out frames to put ν on a scale, so runs trained without `--holdout` keep Σ_net alone.
//!
//! ## The calibration hold-out
//! `train --holdout` keeps frames of every training sequence out of training, [`HOLDOUT_BLOCKS`]
//! runs of consecutive frames each ([`holdout_split`]); `eval --uncertainty --calibrate` fits the
//! scales there by maximum likelihood. The held-out frames stand in for the test recordings, so
//! they should lie as far from the kept ones as the test frames do.

use crate::data::Sample;
use crate::lie::Se3;
use crate::loss::PoseLoss;
use crate::metrics;
use crate::pose::Pose;
use anyhow::{bail, Result};
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Default initial `loss.base` of `train`: −9 (σ floor e^{−4.5} ≈ 0.011 m / 0.64°), below the
/// errors' scale, so the network's own variances carry Σ (module docs). The reference's −3 is
/// `--floor-init -3`.
pub const FLOOR_INIT: f32 = -9.0;

/// Sets lie-full's initial floor (`loss.base`, all six entries); `None` keeps the loss default.
pub fn set_floor_init(loss: &mut dyn PoseLoss, floor: Option<f32>) -> Result<()> {
    let Some(f) = floor else { return Ok(()) };
    if !f.is_finite() {
        bail!("--floor-init must be finite (got {f})");
    }
    match loss.params_mut().iter_mut().find(|p| p.name == "loss.base") {
        Some(p) => p.value.iter_mut().for_each(|v| *v = f),
        None => bail!("--floor-init applies to lie-full only, not {}", loss.name()),
    }
    Ok(())
}

/// Held-out blocks per sequence of runs that did not record theirs: the whole share at its end.
pub const HOLDOUT_BLOCKS_LEGACY: usize = 1;
/// Held-out blocks per sequence of new runs. A sequence's last fifth is where a hand-held scan
/// wanders furthest from the rest: on the built-in scene its frames lie a median 0.10 m / 2.9°
/// from the nearest kept frame, while the test recordings' lie 0.08 m / 1.8° from it. The tails
/// of two halves sit 0.08 m / 2.5° away, closer to what the test split asks, so a scale fitted
/// there transfers to it.
pub const HOLDOUT_BLOCKS: usize = 2;

/// Splits the training samples into (train, held out). Each (scene, sequence) is cut into
/// `blocks` equal runs of consecutive frames, and the last frames of every run are held out,
/// `frac` of the sequence in all (rounded up, never the whole sequence). `blocks = 1` holds out
/// the sequence's end. Order within each part is kept.
pub fn holdout_split(
    samples: Vec<Sample>,
    frac: f64,
    blocks: usize,
) -> Result<(Vec<Sample>, Vec<Sample>)> {
    if !(0.0..1.0).contains(&frac) {
        bail!("the calibration hold-out must be in [0, 1) (got {frac})");
    }
    if blocks == 0 {
        bail!(
            "the calibration hold-out needs at least one block per sequence (--holdout-blocks 0)"
        );
    }
    if frac == 0.0 {
        return Ok((samples, Vec::new()));
    }
    let mut frames: BTreeMap<(String, u32), Vec<u32>> = BTreeMap::new();
    for s in &samples {
        frames
            .entry((s.scene.clone(), s.seq))
            .or_default()
            .push(s.frame);
    }
    // Held-out frame numbers of each sequence.
    let held_of: BTreeMap<(String, u32), std::collections::BTreeSet<u32>> = frames
        .into_iter()
        .map(|(k, mut f)| {
            f.sort_unstable();
            let n = f.len();
            // Never the whole sequence: a one-frame sequence stays in training.
            let n_held = ((n as f64 * frac).ceil() as usize).min(n - 1);
            let b = blocks.min(n_held.max(1));
            let mut held = std::collections::BTreeSet::new();
            for j in 0..b {
                // Run j is positions [j n / b, (j+1) n / b); its share of n_held ends it.
                let end = (j + 1) * n / b;
                let h = (j + 1) * n_held / b - j * n_held / b;
                held.extend(f[end - h..end].iter().copied());
            }
            (k, held)
        })
        .collect();
    let (held, train): (Vec<Sample>, Vec<Sample>) = samples
        .into_iter()
        .partition(|s| held_of[&(s.scene.clone(), s.seq)].contains(&s.frame));
    Ok((train, held))
}

// ---------------------------------------------------------------------------------------------
// χ² distribution.

/// `ln Γ(x)` for x > 0 (Lanczos, g = 7, 9 terms; |error| < 1e-13 for the half-integers used here).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + 7.5;
    for (i, &c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Regularised lower incomplete gamma `P(a, x)`: series for x < a + 1, Lentz's continued
/// fraction for the upper tail otherwise.
fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let lnpre = a * x.ln() - x - ln_gamma(a);
    if x < a + 1.0 {
        let (mut term, mut sum, mut n) = (1.0 / a, 1.0 / a, a);
        for _ in 0..500 {
            n += 1.0;
            term *= x / n;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum.ln() + lnpre).exp()
    } else {
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..500 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-16 {
                break;
            }
        }
        1.0 - (h.ln() + lnpre).exp()
    }
}

/// CDF of χ² with `k` degrees of freedom.
pub fn chi2_cdf(x: f64, k: usize) -> f64 {
    gamma_p(k as f64 / 2.0, x / 2.0)
}

/// Quantile of χ²ₖ: the x with `chi2_cdf(x, k) = p`.
pub fn chi2_quantile(p: f64, k: usize) -> f64 {
    assert!(p > 0.0 && p < 1.0 && k > 0, "chi2_quantile({p}, {k})");
    quantile_of(|x| chi2_cdf(x, k), p, k as f64 + 10.0)
}

/// The x ≥ 0 with `cdf(x) = p`, by bisection (the CDF is monotone), from `[0, hi]` doubled
/// until it holds p.
fn quantile_of(cdf: impl Fn(f64) -> f64, p: f64, mut hi: f64) -> f64 {
    let mut lo = 0.0;
    while cdf(hi) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if cdf(mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Regularised incomplete beta `I_x(a, b)`: its continued fraction (modified Lentz) on the side
/// of `x = (a + 1) / (a + b + 2)` where it converges quickly, the symmetry
/// `I_x(a, b) = 1 − I_{1−x}(b, a)` on the other.
fn beta_i(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front =
        (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_fraction(a, b, x) / a
    } else {
        1.0 - front * beta_fraction(b, a, 1.0 - x) / b
    }
}

/// The continued fraction `1 / (1 + d₁/(1 + d₂/(1 + …)))` of `I_x(a, b)`, with
/// `d_{2m} = m(b − m)x / ((a + 2m − 1)(a + 2m))` and
/// `d_{2m+1} = −(a + m)(a + b + m)x / ((a + 2m)(a + 2m + 1))`.
fn beta_fraction(a: f64, b: f64, x: f64) -> f64 {
    let tiny = 1e-300;
    let clamp = |v: f64| if v.abs() < tiny { tiny } else { v };
    let mut c = 1.0;
    let mut d = 1.0 / clamp(1.0 - (a + b) * x / (a + 1.0));
    let mut h = d;
    for m in 1..1000 {
        let m = m as f64;
        for coef in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 / clamp(1.0 + coef * d);
            c = clamp(1.0 + coef / c);
            h *= d * c;
        }
        if (d * c - 1.0).abs() < 1e-16 {
            break;
        }
    }
    h
}

/// CDF of the squared Mahalanobis distance `d² = δᵀΣ⁻¹δ` of a k-dimensional δ: χ²ₖ when δ is
/// Gaussian with covariance Σ (`dof` None), and when δ is multivariate Student-t with scale
/// matrix Σ and `dof` ν degrees of freedom, `d²/k ~ F(k, ν)`, so
/// `P(d² ≤ x) = I_{x/(x+ν)}(k/2, ν/2)`.
pub fn region_cdf(x: f64, k: usize, dof: Option<f64>) -> f64 {
    match dof {
        None => chi2_cdf(x, k),
        Some(nu) if x > 0.0 => beta_i(k as f64 / 2.0, nu / 2.0, x / (x + nu)),
        Some(_) => 0.0,
    }
}

/// The `d²` bound of the region that holds p: [`region_cdf`]`(q, k, dof) = p`.
pub fn region_quantile(p: f64, k: usize, dof: Option<f64>) -> f64 {
    assert!(p > 0.0 && p < 1.0 && k > 0, "region_quantile({p}, {k})");
    match dof {
        None => chi2_quantile(p, k),
        Some(nu) => {
            assert!(nu > 0.0, "region_quantile: {nu} degrees of freedom");
            quantile_of(|x| region_cdf(x, k, dof), p, k as f64 + 10.0)
        }
    }
}

/// The nominal probabilities of the calibration table: 50 %, 1σ, 90 %, 2σ, 99 %.
pub const LEVELS: [f64; 5] = [0.5, 0.683, 0.9, 0.954, 0.99];

// ---------------------------------------------------------------------------------------------
// One frame.

/// What the uncertainty metrics need of one test frame.
#[derive(Clone, Debug)]
pub struct Frame {
    pub scene: String,
    /// `δ = log_SE3(μ⁻¹X)`, `[ρ, φ]`.
    pub delta: Vector6<f64>,
    /// Predicted Σ, `[ρ, φ]` order.
    pub sigma: Matrix6<f64>,
    /// Translation error, m.
    pub t_err: f64,
    /// Rotation error, degrees.
    pub r_err: f64,
    /// The predicted pose μ (the neighbour term of [`FeatureNovelty`] measures from it).
    pub pred: Pose,
}

impl Frame {
    /// From the predicted pose, its covariance and the ground truth.
    pub fn new(scene: &str, pred: &Pose, sigma: &[[f64; 6]; 6], truth: &Pose) -> Frame {
        let delta = (Se3::from_pose(pred).inverse() * Se3::from_pose(truth)).log();
        Frame {
            scene: scene.to_string(),
            delta,
            sigma: Matrix6::from_fn(|i, j| sigma[i][j]),
            t_err: metrics::translation_error(pred, truth),
            r_err: metrics::rotation_error_deg(pred, truth),
            pred: *pred,
        }
    }

    /// `(d²₆, d²_ρ, d²_φ)`: Mahalanobis distances of δ, its ρ part and its φ part.
    pub fn mahalanobis(&self) -> (f64, f64, f64) {
        (
            quad_inv(&self.sigma, &self.delta),
            quad_inv3(
                &self.sigma.fixed_view::<3, 3>(0, 0).into(),
                &self.delta.fixed_rows::<3>(0).into(),
            ),
            quad_inv3(
                &self.sigma.fixed_view::<3, 3>(3, 3).into(),
                &self.delta.fixed_rows::<3>(3).into(),
            ),
        )
    }

    /// 1σ spread of translation (m) and rotation (rad): `√tr Σ_ρρ`, `√tr Σ_φφ`.
    pub fn spread(&self) -> (f64, f64) {
        let s = &self.sigma;
        (
            (s[(0, 0)] + s[(1, 1)] + s[(2, 2)]).sqrt(),
            (s[(3, 3)] + s[(4, 4)] + s[(5, 5)]).sqrt(),
        )
    }
}

/// `xᵀΣ⁻¹x` by Cholesky; +∞ when Σ is not positive definite.
fn quad_inv(s: &Matrix6<f64>, x: &Vector6<f64>) -> f64 {
    match s.cholesky() {
        Some(c) => x.dot(&c.solve(x)),
        None => f64::INFINITY,
    }
}

fn quad_inv3(s: &Matrix3<f64>, x: &Vector3<f64>) -> f64 {
    match s.cholesky() {
        Some(c) => x.dot(&c.solve(x)),
        None => f64::INFINITY,
    }
}

// ---------------------------------------------------------------------------------------------
// Calibration.

/// Share of `d2` (of k-dimensional δ) in the region of each level: at or under the χ²ₖ
/// quantile, or for a Student-t with `dof` degrees of freedom its [`region_quantile`].
pub fn coverage(d2: &[f64], k: usize, levels: &[f64], dof: Option<f64>) -> Vec<f64> {
    levels
        .iter()
        .map(|&p| {
            let q = region_quantile(p, k, dof);
            d2.iter().filter(|&&d| d <= q).count() as f64 / d2.len().max(1) as f64
        })
        .collect()
}

/// Whether the regions hold the share they claim.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Coverage within 3 binomial standard errors of nominal at every level.
    Calibrated,
    /// Coverage below nominal: Σ too small.
    OverConfident,
    /// Coverage above nominal: Σ too wide.
    UnderConfident,
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Verdict::Calibrated => "calibrated",
            Verdict::OverConfident => "over-confident (Σ too small)",
            Verdict::UnderConfident => "under-confident (Σ too wide)",
        })
    }
}

/// Verdict from the coverage at `levels` over `n` frames: a level is off when it lies more than
/// 3 binomial standard errors `√(p(1−p)/n)` from p; the sign of the largest deviation decides.
pub fn verdict(cov: &[f64], levels: &[f64], n: usize) -> Verdict {
    let mut worst = 0.0f64;
    for (&c, &p) in cov.iter().zip(levels) {
        let z = (c - p) / (p * (1.0 - p) / n.max(1) as f64).sqrt();
        if z.abs() > worst.abs() {
            worst = z;
        }
    }
    if worst < -3.0 {
        Verdict::OverConfident
    } else if worst > 3.0 {
        Verdict::UnderConfident
    } else {
        Verdict::Calibrated
    }
}

/// Post-hoc calibration: `Σ' = D Σ D`, `D = diag(√s_ρ·I₃, √s_φ·I₃)`, i.e. Σ_ρρ scaled by s_ρ,
/// Σ_φφ by s_φ and the cross block by √(s_ρ s_φ).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub scale_rho: f64,
    pub scale_phi: f64,
    /// Frames it was fitted on.
    pub frames: usize,
    /// 90th percentiles of `√tr Σ'_ρρ` (m) and `√tr Σ'_φφ` (rad) on the test split after
    /// calibration: `predict` flags frames above them (top decile).
    #[serde(default)]
    pub top_decile: Option<(f64, f64)>,
    /// Fitted on the predictive Σ with the [`FeatureNovelty`] term (`Σ_net + ν²·Σ̄`), which
    /// it then scales; false: on the network's Σ alone.
    #[serde(default)]
    pub with_novelty: bool,
    /// The predictive Σ it was fitted on also had the neighbour term (`+ M`); false for
    /// calibrations written before it existed.
    #[serde(default)]
    pub with_neighbours: bool,
    /// δ's distribution: multivariate Student-t with this many degrees of freedom and scale
    /// matrix Σ' (its regions from [`region_quantile`]); None, and in calibrations written
    /// before it existed: Gaussian with covariance Σ'.
    #[serde(default)]
    pub dof: Option<f64>,
}

/// `eval --uncertainty` writes the overall [`Summary`] of a run folder here; `report` plots it.
pub const SUMMARY_FILE: &str = "uncertainty.json";

/// `eval --uncertainty` writes every scored frame here (one row each), for users' own plots
/// and fits: see [`write_frames_csv`].
pub const FRAMES_FILE: &str = "uncertainty_frames.csv";

/// Key of the calibration in a checkpoint's `extra` map.
pub const CHECKPOINT_KEY: &str = "uncertainty_calibration";

impl Calibration {
    pub fn identity() -> Self {
        Calibration {
            scale_rho: 1.0,
            scale_phi: 1.0,
            frames: 0,
            top_decile: None,
            with_novelty: false,
            with_neighbours: false,
            dof: None,
        }
    }

    /// `D Σ D`.
    pub fn apply(&self, sigma: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
        let d = |i: usize| {
            if i < 3 {
                self.scale_rho.sqrt()
            } else {
                self.scale_phi.sqrt()
            }
        };
        std::array::from_fn(|i| std::array::from_fn(|j| d(i) * sigma[i][j] * d(j)))
    }

    pub fn apply_frame(&self, f: &Frame) -> Frame {
        let s: [[f64; 6]; 6] = std::array::from_fn(|i| std::array::from_fn(|j| f.sigma[(i, j)]));
        let s = self.apply(&s);
        Frame {
            sigma: Matrix6::from_fn(|i, j| s[i][j]),
            ..f.clone()
        }
    }

    /// Maximum-likelihood fit of `(s_ρ, s_φ)` under δ ~ N(0, DΣD): [`Calibration::fit_with`]
    /// with no degrees of freedom.
    pub fn fit(frames: &[Frame]) -> Result<Calibration> {
        Calibration::fit_with(frames, None)
    }

    /// Maximum-likelihood fit of `(s_ρ, s_φ)` under δ ~ N(0, DΣD) (`dof` None) or δ
    /// multivariate Student-t with scale matrix DΣD and `dof` ν degrees of freedom.
    /// With `a = s_ρ^{−½}`, `b = s_φ^{−½}` and δ's Mahalanobis parts `A = δ_ρᵀPδ_ρ`,
    /// `B = δ_ρᵀPδ_φ`, `C = δ_φᵀPδ_φ` (P = Σ⁻¹), frame i's `d² = a²A + 2abB + b²C`.
    /// Gaussian NLL: `½Σd² − 3N(ln a + ln b)`, strictly convex for a, b > 0, so damped Newton in
    /// (a, b) from the closed-form one-scale fit converges to the unique minimum. Student-t NLL:
    /// `Σ (ν+6)/2 · ln(1 + d²/ν) − 3N(ln a + ln b)`, minimised by EM: each round weights frame i
    /// by `(ν + 6) / (ν + d²ᵢ)` at the current scales and solves the weighted Gaussian problem
    /// (the same Newton), which never raises the NLL. Frames whose Σ is not positive definite
    /// are skipped.
    pub fn fit_with(frames: &[Frame], dof: Option<f64>) -> Result<Calibration> {
        let mut parts: Vec<[f64; 3]> = Vec::with_capacity(frames.len());
        for f in frames {
            let Some(c) = f.sigma.cholesky() else {
                continue;
            };
            let p = c.inverse();
            let r: Vector3<f64> = f.delta.fixed_rows::<3>(0).into();
            let q: Vector3<f64> = f.delta.fixed_rows::<3>(3).into();
            let prr: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into();
            let prq: Matrix3<f64> = p.fixed_view::<3, 3>(0, 3).into();
            let pqq: Matrix3<f64> = p.fixed_view::<3, 3>(3, 3).into();
            parts.push([r.dot(&(prr * r)), r.dot(&(prq * q)), q.dot(&(pqq * q))]);
        }
        if parts.is_empty() {
            bail!("no frames with a positive-definite covariance to calibrate on");
        }
        if let Some(nu) = dof {
            if !(nu.is_finite() && nu > 0.0) {
                bail!("a Student-t calibration needs positive degrees of freedom (got {nu})");
            }
        }
        let weighted = |w: &dyn Fn(&[f64; 3]) -> f64| {
            parts.iter().fold([0.0; 3], |acc, p| {
                let u = w(p);
                [acc[0] + u * p[0], acc[1] + u * p[1], acc[2] + u * p[2]]
            })
        };
        let [sa, sb, sc] = weighted(&|_| 1.0);
        if !(sa > 0.0 && sc > 0.0) {
            bail!("calibration frames have zero error; nothing to fit");
        }
        let nf = parts.len() as f64;
        let (mut a, mut b) = newton_scales([sa, sb, sc], nf);
        if let Some(nu) = dof {
            for _ in 0..1000 {
                let sums = weighted(&|p| {
                    (nu + 6.0) / (nu + a * a * p[0] + 2.0 * a * b * p[1] + b * b * p[2])
                });
                let (na, nb) = newton_scales(sums, nf);
                let moved = ((na - a) / a).abs().max(((nb - b) / b).abs());
                (a, b) = (na, nb);
                if moved < 1e-12 {
                    break;
                }
            }
        }
        Ok(Calibration {
            scale_rho: 1.0 / (a * a),
            scale_phi: 1.0 / (b * b),
            frames: parts.len(),
            top_decile: None,
            with_novelty: false,
            with_neighbours: false,
            dof,
        })
    }
}

/// The (a, b) that minimise `½(a²A + 2abB + b²C) − 3N(ln a + ln b)` for sums `[A, B, C]` with
/// A, C > 0. Its Hessian `[[A + 3N/a², B], [B, C + 3N/b²]]` is positive definite for a, b > 0
/// (A C ≥ B²), so Newton's step in (a, b) always descends; it is halved until it keeps a, b > 0
/// and lowers the objective. (In (ln a, ln b) the Hessian can be indefinite when the blocks need
/// very different scales.) Start: one common scale, a = b = √(6N / (A + 2B + C)).
fn newton_scales([sa, sb, sc]: [f64; 3], nf: f64) -> (f64, f64) {
    let f = |a: f64, b: f64| {
        0.5 * (a * a * sa + 2.0 * a * b * sb + b * b * sc) - 3.0 * nf * (a.ln() + b.ln())
    };
    let a0 = (6.0 * nf / (sa + 2.0 * sb + sc)).sqrt();
    let (mut a, mut b) = (a0, a0);
    for _ in 0..200 {
        let ga = a * sa + b * sb - 3.0 * nf / a;
        let gb = b * sc + a * sb - 3.0 * nf / b;
        let haa = sa + 3.0 * nf / (a * a);
        let hbb = sc + 3.0 * nf / (b * b);
        let det = haa * hbb - sb * sb;
        let da = (hbb * ga - sb * gb) / det;
        let db = (haa * gb - sb * ga) / det;
        let f0 = f(a, b);
        let mut t = 1.0;
        while t > 1e-12 {
            let (na, nb) = (a - t * da, b - t * db);
            if na > 0.0 && nb > 0.0 && f(na, nb) <= f0 {
                break;
            }
            t *= 0.5;
        }
        if t <= 1e-12 {
            break;
        }
        a -= t * da;
        b -= t * db;
        if (t * da / a).abs().max((t * db / b).abs()) < 1e-13 {
            break;
        }
    }
    (a, b)
}

impl Calibration {
    /// The frames as this calibration scores them: Σ formed from the network's Σ (`net`) and,
    /// when the calibration was fitted with it, the novelty term, then scaled.
    pub fn calibrated(
        &self,
        net: &[Frame],
        feats: &[Vec<f32>],
        nov: Option<&FeatureNovelty>,
    ) -> Vec<Frame> {
        let pre = match nov.filter(|_| self.with_novelty) {
            Some(n) => with_novelty(net, feats, n),
            None => net.to_vec(),
        };
        pre.iter().map(|f| self.apply_frame(f)).collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Feature novelty.

/// Neighbours a frame's novelty averages over.
pub const NOVELTY_K: usize = 10;
/// Bandwidth of the neighbour term's kernel, as a share of the held-out frames' median
/// novelty distance (the ν scale): a bank frame whose features lie this much farther than the
/// nearest one's weighs e^{-1/2} of it.
pub const NOVELTY_KERNEL: f64 = 0.4;
/// Most training frames kept in the bank (evenly spaced when there are more), so a checkpoint
/// grows by at most this × features × 4 bytes (32 MiB at the default 2048 hidden units).
pub const NOVELTY_BANK_MAX: usize = 4096;
/// Key of [`NoveltyMeta`] in a checkpoint's `extra` map.
pub const NOVELTY_KEY: &str = "uncertainty_novelty";
/// Name of the bank tensor `[frames, features]` in a checkpoint.
pub const NOVELTY_TENSOR: &str = "novelty.bank";
/// Name of the bank frames' true poses `[frames, 7]` (t, then q as w x y z) in a checkpoint.
pub const NOVELTY_POSES: &str = "novelty.poses";

/// What [`FeatureNovelty`] keeps beside its bank.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoveltyMeta {
    pub k: usize,
    /// Median raw score of the held-out frames: ν = raw score / scale is 1 there.
    pub scale: f64,
    /// Mean of the network's Σ over the held-out frames, `[ρ, φ]`.
    pub sigma_bar: [[f64; 6]; 6],
    pub held_frames: usize,
    /// The neighbour term's kernel bandwidth over `scale` ([`NOVELTY_KERNEL`]); `None` in
    /// banks fitted before the kernel, whose M is the plain moment of the `k` nearest frames
    /// (kept, so their stored calibration still scores the Σ it was fitted on).
    #[serde(default)]
    pub kernel: Option<f64>,
}

/// The network's own measure of how unlike its training frames an image is, added to its Σ.
///
/// Why: the lie-full head learns Σ from the training frames' residuals, and those say little
/// about frames it never saw: its spread varies by 5–10 % between test frames while their
/// errors vary far more, and how far a frame lies from the training frames (which the head
/// cannot see) is what sets most of its error. The features the network's last layer reads do
/// see it: a frame whose features lie far from every training frame's is one the network has
/// to extrapolate to. So the predictive covariance is `Σ = Σ_net + ν²·Σ̄`, with ν the mean
/// Euclidean distance from the frame's features to its [`NOVELTY_K`] nearest training frames'
/// features over the median of that distance on the held-out frames, and Σ̄ the network's mean
/// Σ there: on a typical held-out frame the two parts weigh the same.
///
/// Distance alone misses the frames whose features look familiar but resemble training frames
/// taken from elsewhere (a wall seen from two places): they lie close to the bank, yet their
/// pose is ambiguous. The bank shows it: with its frames' true poses `X_j` stored beside it,
/// `M = Σ_j w_j δ_j δ_jᵀ` with `δ_j = log(μ⁻¹X_j)` is the second moment of where the frames
/// that look like this one were taken, about the predicted pose μ, in δ's own coordinates and
/// units. The weights are a kernel on how much farther each bank frame's features lie than the
/// nearest one's, `w_j ∝ exp(−½((d_j − d_min)/h)²)` with `h` = [`NOVELTY_KERNEL`] × the ν
/// scale: every frame about as close as the nearest counts, however many there are (a
/// fixed k = 10 drew on two or three stretches of the recordings and left out look-alikes a
/// little farther off). M is large when those frames disagree with each other or with the
/// prediction. So the predictive covariance is `Σ_net + ν²·Σ̄ + M` (no weight fitted: M is
/// already in m² and rad²). Nothing in it looks at the frame's error; `--calibrate` then
/// scales the sum as before. Banks stored before the poses were (no [`NOVELTY_POSES`]) give
/// `Σ_net + ν²·Σ̄`; those stored before the kernel keep the moment of their `k` nearest.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureNovelty {
    /// Row-major `[frames, dim]`.
    pub bank: Vec<f32>,
    pub dim: usize,
    /// The bank frames' true poses, row for row; empty without the neighbour term.
    pub poses: Vec<Pose>,
    pub meta: NoveltyMeta,
}

impl FeatureNovelty {
    /// From the training frames' features (the bank, at most [`NOVELTY_BANK_MAX`] of them,
    /// evenly spaced) and their true poses (empty: no neighbour term), the held-out frames'
    /// features and their network Σ.
    pub fn fit(
        train: &[Vec<f32>],
        train_poses: &[Pose],
        held: &[Vec<f32>],
        held_sigma: &[Matrix6<f64>],
        k: usize,
    ) -> Result<FeatureNovelty> {
        let dim = train.first().map_or(0, Vec::len);
        if train.len() < k || k == 0 || dim == 0 {
            bail!(
                "feature novelty needs at least {k} training frames with features (got {})",
                train.len()
            );
        }
        if held.is_empty() || held.len() != held_sigma.len() {
            bail!("feature novelty needs held-out frames with their covariance");
        }
        if train.iter().chain(held).any(|f| f.len() != dim) {
            bail!("feature novelty: frames with different feature sizes");
        }
        if !train_poses.is_empty() && train_poses.len() != train.len() {
            bail!(
                "feature novelty: {} training poses for {} training frames",
                train_poses.len(),
                train.len()
            );
        }
        let n = train.len().min(NOVELTY_BANK_MAX);
        let mut bank = Vec::with_capacity(n * dim);
        let mut poses = Vec::new();
        for i in 0..n {
            bank.extend_from_slice(&train[i * train.len() / n]);
            if !train_poses.is_empty() {
                poses.push(train_poses[i * train.len() / n]);
            }
        }
        let mut nov = FeatureNovelty {
            bank,
            dim,
            poses,
            meta: NoveltyMeta {
                k,
                scale: 1.0,
                sigma_bar: [[0.0; 6]; 6],
                held_frames: held.len(),
                kernel: Some(NOVELTY_KERNEL),
            },
        };
        let mut raw: Vec<f64> = held.iter().map(|f| nov.raw_score(f)).collect();
        raw.sort_by(f64::total_cmp);
        let m = raw.len();
        let med = if m % 2 == 1 {
            raw[m / 2]
        } else {
            0.5 * (raw[m / 2 - 1] + raw[m / 2])
        };
        if !(med.is_finite() && med > 0.0) {
            bail!("feature novelty: the held-out frames' features coincide with training frames'");
        }
        nov.meta.scale = med;
        let mut bar = Matrix6::<f64>::zeros();
        for s in held_sigma {
            bar += s;
        }
        bar /= held_sigma.len() as f64;
        nov.meta.sigma_bar = std::array::from_fn(|i| std::array::from_fn(|j| bar[(i, j)]));
        Ok(nov)
    }

    /// `(squared distance, row)` from `f` to every bank row, in row order.
    fn distances(&self, f: &[f32]) -> Vec<(f64, usize)> {
        assert_eq!(f.len(), self.dim, "feature novelty: feature size");
        self.bank
            .chunks(self.dim)
            .map(|b| {
                b.iter()
                    .zip(f)
                    .map(|(x, y)| {
                        let e = f64::from(*x) - f64::from(*y);
                        e * e
                    })
                    .sum::<f64>()
            })
            .zip(0..)
            .collect()
    }

    /// The `k` nearest of the rows `d` ([`FeatureNovelty::distances`]), in no particular order.
    fn nearest(&self, mut d: Vec<(f64, usize)>) -> Vec<(f64, usize)> {
        let k = self.meta.k.min(d.len());
        // Ties broken by row, so the same frames are chosen on every run.
        d.select_nth_unstable_by(k - 1, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        d.truncate(k);
        d
    }

    /// Mean Euclidean distance from `f` to its `k` nearest bank rows.
    pub fn raw_score(&self, f: &[f32]) -> f64 {
        let d = self.nearest(self.distances(f));
        d.iter().map(|v| v.0.sqrt()).sum::<f64>() / d.len() as f64
    }

    /// True when the bank carries its frames' poses (the neighbour term).
    pub fn has_poses(&self) -> bool {
        !self.poses.is_empty()
    }

    /// `M = Σ_j w_j δ_j δ_jᵀ`, `δ_j = log(μ⁻¹X_j)` over the bank rows weighted by the kernel
    /// (the `k` nearest, equally, in banks fitted before it; `[ρ, φ]`, m² and rad²); `None`
    /// without stored poses.
    pub fn neighbour_moment(&self, f: &[f32], pred: &Pose) -> Option<Matrix6<f64>> {
        self.terms(f, pred).1
    }

    /// `(ν, M)` from one search of the bank (M `None` without stored poses).
    pub fn terms(&self, f: &[f32], pred: &Pose) -> (f64, Option<Matrix6<f64>>) {
        let all = self.distances(f);
        let near = self.nearest(all.clone());
        let nu = near.iter().map(|v| v.0.sqrt()).sum::<f64>() / near.len() as f64 / self.meta.scale;
        let m = self.has_poses().then(|| {
            let inv = Se3::from_pose(pred).inverse();
            let weighted: Vec<(f64, usize)> = match self.meta.kernel {
                None => near.iter().map(|&(_, j)| (1.0, j)).collect(),
                Some(c) => {
                    let h = c * self.meta.scale;
                    // The nearest row is among the k nearest.
                    let dmin = near
                        .iter()
                        .map(|v| v.0)
                        .fold(f64::INFINITY, f64::min)
                        .sqrt();
                    // Rows past 6h weigh under e^-18 of the nearest: skipped.
                    all.iter()
                        .filter_map(|&(d2, j)| {
                            let x = (d2.sqrt() - dmin) / h;
                            (x < 6.0).then(|| ((-0.5 * x * x).exp(), j))
                        })
                        .collect()
                }
            };
            let wsum: f64 = weighted.iter().map(|v| v.0).sum();
            let mut m = Matrix6::<f64>::zeros();
            for &(w, j) in &weighted {
                let e = (inv * Se3::from_pose(&self.poses[j])).log();
                m += e * e.transpose() * w;
            }
            m / wsum
        });
        (nu, m)
    }

    /// ν: the raw score over the held-out frames' median.
    pub fn nu(&self, f: &[f32]) -> f64 {
        self.raw_score(f) / self.meta.scale
    }

    /// `Σ_net + ν²·Σ̄ + M` for a frame with features `f` predicted at `pred` (M only with
    /// stored poses).
    pub fn add(&self, sigma: &Matrix6<f64>, f: &[f32], pred: &Pose) -> Matrix6<f64> {
        self.add_terms(sigma, self.terms(f, pred))
    }

    /// [`FeatureNovelty::add`] from terms already computed by [`FeatureNovelty::terms`].
    pub fn add_terms(
        &self,
        sigma: &Matrix6<f64>,
        (nu, m): (f64, Option<Matrix6<f64>>),
    ) -> Matrix6<f64> {
        let v = nu * nu;
        let s = sigma + Matrix6::from_fn(|i, j| v * self.meta.sigma_bar[i][j]);
        match m {
            Some(m) => s + m,
            None => s,
        }
    }

    /// Stores the bank and its metadata in a checkpoint (replacing earlier ones).
    pub fn store(&self, ck: &mut crate::io::Checkpoint) -> Result<()> {
        let rows = self.bank.len() / self.dim;
        ck.novelty
            .retain(|(n, _)| n != NOVELTY_TENSOR && n != NOVELTY_POSES);
        ck.novelty.push((
            NOVELTY_TENSOR.to_string(),
            crate::Tensor::from_vec(&[rows, self.dim], self.bank.clone()),
        ));
        if self.has_poses() {
            let p: Vec<f32> = self
                .poses
                .iter()
                .flat_map(|p| p.t.iter().chain(&p.q).map(|&v| v as f32))
                .collect();
            ck.novelty.push((
                NOVELTY_POSES.to_string(),
                crate::Tensor::from_vec(&[rows, 7], p),
            ));
        }
        ck.extra
            .insert(NOVELTY_KEY.into(), serde_json::to_string(&self.meta)?);
        Ok(())
    }

    /// The stored one, if the checkpoint has both parts; an error if they disagree.
    pub fn load(ck: &crate::io::Checkpoint) -> Result<Option<FeatureNovelty>> {
        let (Some(meta), Some((_, t))) = (
            ck.extra.get(NOVELTY_KEY),
            ck.novelty.iter().find(|(n, _)| n == NOVELTY_TENSOR),
        ) else {
            return Ok(None);
        };
        let meta: NoveltyMeta = serde_json::from_str(meta)
            .map_err(|e| anyhow::anyhow!("invalid `{NOVELTY_KEY}`: {e}"))?;
        let shape = t.shape();
        if shape.len() != 2 || shape[0] == 0 || shape[1] == 0 || meta.k == 0 {
            bail!("`{NOVELTY_TENSOR}` has shape {shape:?}; expected [frames, features]");
        }
        if !(meta.scale.is_finite() && meta.scale > 0.0) || t.data().iter().any(|v| !v.is_finite())
        {
            bail!("`{NOVELTY_TENSOR}` or its scale is not finite and positive");
        }
        let poses = match ck.novelty.iter().find(|(n, _)| n == NOVELTY_POSES) {
            None => Vec::new(),
            Some((_, p)) => {
                if p.shape() != [shape[0], 7] {
                    bail!(
                        "`{NOVELTY_POSES}` has shape {:?}; expected [{}, 7] like `{NOVELTY_TENSOR}`",
                        p.shape(),
                        shape[0]
                    );
                }
                let rows: Vec<Pose> = p
                    .data()
                    .chunks(7)
                    .map(|r| {
                        let v: Vec<f64> = r.iter().map(|&x| f64::from(x)).collect();
                        let n = (v[3] * v[3] + v[4] * v[4] + v[5] * v[5] + v[6] * v[6]).sqrt();
                        Pose {
                            t: [v[0], v[1], v[2]],
                            q: [v[3] / n, v[4] / n, v[5] / n, v[6] / n],
                        }
                    })
                    .collect();
                if rows
                    .iter()
                    .any(|p| !p.t.iter().chain(&p.q).all(|v| v.is_finite()))
                {
                    bail!("`{NOVELTY_POSES}` holds a pose that is not finite or a zero quaternion");
                }
                rows
            }
        };
        Ok(Some(FeatureNovelty {
            bank: t.data().to_vec(),
            dim: shape[1],
            poses,
            meta,
        }))
    }
}

// ---------------------------------------------------------------------------------------------
// Ranking.

/// Ranks 1..n, ties given their average rank.
fn ranks(x: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..x.len()).collect();
    idx.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            r[k] = avg;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation (Pearson on average ranks); NaN for fewer than 2 points or a
/// constant input.
pub fn spearman(x: &[f64], y: &[f64]) -> f64 {
    assert_eq!(x.len(), y.len(), "spearman: lengths differ");
    let n = x.len();
    if n < 2 {
        return f64::NAN;
    }
    let (rx, ry) = (ranks(x), ranks(y));
    let m = (n as f64 + 1.0) / 2.0;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in rx.iter().zip(&ry) {
        sxy += (a - m) * (b - m);
        sxx += (a - m) * (a - m);
        syy += (b - m) * (b - m);
    }
    sxy / (sxx * syy).sqrt()
}

/// Frames per block of [`spearman_interval`]: consecutive frames of a recording err alike, so
/// resampling single frames would overstate how much 200 test frames tell.
pub const BOOT_BLOCK: usize = 10;
/// Bootstrap draws of [`spearman_interval`].
pub const BOOT_DRAWS: usize = 1000;

/// 95 % interval of Spearman's ρ between `x` and `y` by a moving-block bootstrap: each draw
/// concatenates blocks of `block` consecutive frames starting anywhere (seeded, so repeatable)
/// up to the original length; the 2.5th and 97.5th percentiles of the draws' ρ. NaN bounds when
/// there are fewer frames than one block or no draw is defined.
pub fn spearman_interval(
    x: &[f64],
    y: &[f64],
    block: usize,
    draws: usize,
    seed: u64,
) -> (f64, f64) {
    assert_eq!(x.len(), y.len(), "spearman_interval: lengths differ");
    let (mut bx, mut by) = (Vec::with_capacity(x.len()), Vec::with_capacity(x.len()));
    block_bootstrap_interval(x.len(), block, draws, seed, |idx| {
        bx.clear();
        by.clear();
        bx.extend(idx.iter().map(|&i| x[i]));
        by.extend(idx.iter().map(|&i| y[i]));
        Some(spearman(&bx, &by)).filter(|r| r.is_finite())
    })
}

/// 95 % interval of a statistic of `n` frames in recording order by a moving-block bootstrap:
/// each draw concatenates blocks of `block` consecutive indices starting anywhere (seeded) up
/// to `n`, and `stat` is evaluated on them (`None`: undefined on that draw); the 2.5th and
/// 97.5th percentiles. NaN bounds for fewer frames than one block or no defined draw.
pub fn block_bootstrap_interval(
    n: usize,
    block: usize,
    draws: usize,
    seed: u64,
    mut stat: impl FnMut(&[usize]) -> Option<f64>,
) -> (f64, f64) {
    use rand::{Rng, SeedableRng};
    if block == 0 || n < block.max(2) || draws == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut idx = Vec::with_capacity(n);
    let mut v: Vec<f64> = (0..draws)
        .filter_map(|_| {
            idx.clear();
            while idx.len() < n {
                let s = rng.gen_range(0..=n - block);
                let take = block.min(n - idx.len());
                idx.extend(s..s + take);
            }
            stat(&idx)
        })
        .collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
    (q(0.025), q(0.975))
}

/// 95 % intervals of the 6-D coverage at each of `levels` ([`block_bootstrap_interval`] with
/// [`BOOT_BLOCK`] and [`BOOT_DRAWS`]), regions as in [`coverage`].
pub fn coverage_intervals(frames: &[Frame], levels: &[f64], dof: Option<f64>) -> Vec<(f64, f64)> {
    let d2: Vec<f64> = frames.iter().map(|f| f.mahalanobis().0).collect();
    levels
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            let q = region_quantile(p, 6, dof);
            block_bootstrap_interval(d2.len(), BOOT_BLOCK, BOOT_DRAWS, 10 + i as u64, |idx| {
                Some(idx.iter().filter(|&&j| d2[j] <= q).count() as f64 / idx.len() as f64)
            })
        })
        .collect()
}

/// The kept fractions of the sparsification curves: 100 %, 90 %, … 10 %.
pub const KEPT: [f64; 10] = [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1];

/// Sparsification: for each kept fraction, the median error of the `⌈fraction·n⌉` frames with the
/// smallest `unc` (ties broken by frame order), and the same with frames ordered by `err`
/// itself (the oracle). Returns (curve, oracle).
pub fn sparsification(unc: &[f64], err: &[f64], kept: &[f64]) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(unc.len(), err.len(), "sparsification: lengths differ");
    let curve = |key: &[f64]| -> Vec<f64> {
        let mut idx: Vec<usize> = (0..key.len()).collect();
        idx.sort_by(|&a, &b| key[a].total_cmp(&key[b]));
        kept.iter()
            .map(|&f| {
                let m = ((f * key.len() as f64).ceil() as usize).clamp(1, key.len().max(1));
                let mut e: Vec<f64> = idx.iter().take(m).map(|&i| err[i]).collect();
                if e.is_empty() {
                    f64::NAN
                } else {
                    metrics::median(&mut e)
                }
            })
            .collect()
    };
    (curve(unc), curve(err))
}

/// Area between a sparsification curve and its oracle over the removed fraction `1 − kept`
/// (trapezoids; same units as the error). 0 is a perfect ranking.
pub fn ause(curve: &[f64], oracle: &[f64], kept: &[f64]) -> f64 {
    let gap: Vec<f64> = curve.iter().zip(oracle).map(|(c, o)| c - o).collect();
    (1..kept.len())
        .map(|i| 0.5 * (gap[i] + gap[i - 1]) * (kept[i - 1] - kept[i]).abs())
        .sum()
}

/// One test recording's share of a report: where in a split Σ holds and where it does not.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordingRow {
    pub seq: u32,
    pub frames: usize,
    /// Median translation (m) and rotation (°) error.
    pub median_t: f64,
    pub median_r: f64,
    /// 6-D coverage at 68.3 % and 95.4 %.
    pub coverage: [f64; 2],
}

/// The frames grouped by recording (`seqs[i]` is frame i's), in recording order; regions as in
/// [`coverage`].
pub fn by_recording(frames: &[Frame], seqs: &[u32], dof: Option<f64>) -> Vec<RecordingRow> {
    assert_eq!(
        frames.len(),
        seqs.len(),
        "by_recording: frames and recordings"
    );
    let mut groups: BTreeMap<u32, Vec<&Frame>> = BTreeMap::new();
    for (f, &q) in frames.iter().zip(seqs) {
        groups.entry(q).or_default().push(f);
    }
    groups
        .into_iter()
        .map(|(seq, fr)| {
            let d2: Vec<f64> = fr.iter().map(|f| f.mahalanobis().0).collect();
            let c = coverage(&d2, 6, &[LEVELS[1], LEVELS[3]], dof);
            let mut t: Vec<f64> = fr.iter().map(|f| f.t_err).collect();
            let mut r: Vec<f64> = fr.iter().map(|f| f.r_err).collect();
            RecordingRow {
                seq,
                frames: fr.len(),
                median_t: metrics::median(&mut t),
                median_r: metrics::median(&mut r),
                coverage: [c[0], c[1]],
            }
        })
        .collect()
}

/// The per-recording table of a report.
pub fn recordings_markdown(rows: &[RecordingRow], calibrated: bool) -> String {
    let mut s = format!(
        "Per test recording ({} Σ):\n\n| recording | frames | median t (m) | median r (°) | 6-D at \
         68.3 % | 6-D at 95.4 % |\n|---|---|---|---|---|---|\n",
        if calibrated { "calibrated" } else { "uncalibrated" }
    );
    for r in rows {
        s.push_str(&format!(
            "| seq-{:02} | {} | {:.3} | {:.2} | {} | {} |\n",
            r.seq,
            r.frames,
            r.median_t,
            r.median_r,
            pct(r.coverage[0]),
            pct(r.coverage[1])
        ));
    }
    s.push('\n');
    s
}

// ---------------------------------------------------------------------------------------------
// `eval --uncertainty` and `--calibrate`.

/// A restored run's frames: prediction, the network's own covariance and error of each sample
/// (evaluation mode), with the features its last layer read.
pub fn frames_of(
    r: &mut crate::eval::Restored,
    samples: Vec<Sample>,
) -> Result<(Vec<Frame>, Vec<Vec<f32>>)> {
    use crate::data::{Loader, LoaderConfig};
    let mut lc = LoaderConfig {
        batch_size: 16,
        shuffle: false,
        ..LoaderConfig::default()
    };
    lc.transform.resize = Some(r.cfg.size);
    let l = Loader::new(samples, lc);
    let (outs, feats) = crate::train::predict_outputs_features(&mut r.net, &l)?;
    let frames = l
        .samples()
        .iter()
        .zip(&outs)
        .map(|(s, o)| {
            let sigma = r
                .loss
                .covariance(o)
                .ok_or_else(|| anyhow::anyhow!("{} predicts no covariance", r.loss.name()))?;
            Ok(Frame::new(&s.scene, &r.loss.predict(o), &sigma, &s.pose))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((frames, feats))
}

/// The frames with the novelty term added to their Σ.
pub fn with_novelty(frames: &[Frame], feats: &[Vec<f32>], nov: &FeatureNovelty) -> Vec<Frame> {
    assert_eq!(
        frames.len(),
        feats.len(),
        "with_novelty: frames and features"
    );
    frames
        .iter()
        .zip(feats)
        .map(|(f, x)| Frame {
            sigma: nov.add(&f.sigma, x, &f.pred),
            ..f.clone()
        })
        .collect()
}

/// One row of [`FRAMES_FILE`]: which split the frame is from, its scored frame (network's Σ),
/// its feature novelty ν when the run has the term, and the Σ the report scores (predictive,
/// calibrated when a calibration is applied).
pub struct FrameRow<'a> {
    pub split: &'a str,
    pub net: &'a Frame,
    pub nu: Option<f64>,
    pub scored: &'a Frame,
    /// The frame's recording (`seq-NN`) and number in it.
    pub seq: u32,
    pub frame: u32,
}

/// Writes the rows as CSV: `split,scene,t_err_m,r_err_deg,delta_0..5` (δ = log(μ⁻¹X), `[ρ, φ]`),
/// `nu`, `d2` (6-D Mahalanobis distance under the scored Σ), then the upper triangles of the
/// network's Σ (`net_ij`) and of the scored Σ (`sigma_ij`), row by row, and last the frame's
/// recording and number in it (`seq`, `frame`).
pub fn write_frames_csv(path: &Path, rows: &[FrameRow]) -> Result<()> {
    let mut out = String::from("split,scene,t_err_m,r_err_deg");
    for i in 0..6 {
        out.push_str(&format!(",delta_{i}"));
    }
    out.push_str(",nu,d2");
    for pre in ["net", "sigma"] {
        for i in 0..6 {
            for j in i..6 {
                out.push_str(&format!(",{pre}_{i}{j}"));
            }
        }
    }
    out.push_str(",seq,frame\n");
    for r in rows {
        out.push_str(&format!(
            "{},{},{:e},{:e}",
            r.split, r.net.scene, r.net.t_err, r.net.r_err
        ));
        for v in r.net.delta.iter() {
            out.push_str(&format!(",{v:e}"));
        }
        match r.nu {
            Some(v) => out.push_str(&format!(",{v:e}")),
            None => out.push(','),
        }
        out.push_str(&format!(",{:e}", r.scored.mahalanobis().0));
        for s in [&r.net.sigma, &r.scored.sigma] {
            for i in 0..6 {
                for j in i..6 {
                    out.push_str(&format!(",{:e}", s[(i, j)]));
                }
            }
        }
        out.push_str(&format!(",{},{}\n", r.seq, r.frame));
    }
    crate::io::write_atomic(path, |w| Ok(w.write_all(out.as_bytes())?))
}

/// 90th percentile (nearest rank) of `x`.
fn p90(x: &mut [f64]) -> f64 {
    x.sort_by(f64::total_cmp);
    x[((0.9 * x.len() as f64).ceil() as usize).clamp(1, x.len()) - 1]
}

fn pct(v: f64) -> String {
    format!("{:.1} %", 100.0 * v)
}

/// Everything `eval --uncertainty` measures on one group of test frames (a scene, or all);
/// written to `RUN/uncertainty.json` for `report`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Summary {
    pub title: String,
    pub frames: usize,
    pub levels: Vec<f64>,
    /// Coverage of the 6-D, ρ and φ regions, before calibration.
    pub coverage: [Vec<f64>; 3],
    /// The same with the stored calibration applied.
    pub coverage_calibrated: Option<[Vec<f64>; 3]>,
    /// Degrees of freedom of the calibrated regions (Student-t); None: Gaussian (χ²).
    #[serde(default)]
    pub calibrated_dof: Option<f64>,
    pub spearman_t: f64,
    pub spearman_r: f64,
    pub kept: Vec<f64>,
    /// Sparsification by √tr Σ_ρρ (m) and its oracle.
    pub sparse_t: (Vec<f64>, Vec<f64>),
    /// Sparsification by √tr Σ_φφ (°) and its oracle.
    pub sparse_r: (Vec<f64>, Vec<f64>),
    pub ause_t: f64,
    pub ause_r: f64,
    /// Constant mean-pose predictor's median errors (m, °) on the same frames.
    pub constant: (f64, f64),
    /// Reference ranking: Spearman between each frame's distance to its nearest training frame
    /// ([`crate::baseline::novelty`], from the true pose) and its translation / rotation error.
    #[serde(default)]
    pub novelty_spearman: Option<(f64, f64)>,
    /// 95 % intervals of `spearman_t` and `spearman_r` ([`spearman_interval`]).
    #[serde(default)]
    pub spearman_interval: Option<[(f64, f64); 2]>,
    /// When Σ includes the [`FeatureNovelty`] term (then the fields above are of that
    /// predictive Σ): Spearman of the network's Σ alone, t and r, and their 95 % intervals.
    #[serde(default)]
    pub spearman_network: Option<(f64, f64)>,
    #[serde(default)]
    pub spearman_network_interval: Option<[(f64, f64); 2]>,
    /// 95 % intervals of the calibrated 6-D coverage at each level ([`coverage_intervals`]).
    #[serde(default)]
    pub coverage_calibrated_interval: Option<Vec<(f64, f64)>>,
    /// Diagnostic, from these test frames' own errors (so never a calibration): the per-block
    /// scales ρ, φ a maximum-likelihood fit on them would choose, and the 6-D coverage at each
    /// level under those. Beside the calibrated column it splits a miss into what the held-out
    /// frames' scales get wrong on this split and what no scale per block can fix (Σ's shape).
    #[serde(default)]
    pub test_fitted: Option<((f64, f64), Vec<f64>)>,
}

/// Coverage of the 6-D, ρ and φ regions. A block of a multivariate t is a t with the same
/// degrees of freedom, so the blocks take the same `dof`.
fn coverages(fr: &[Frame], dof: Option<f64>) -> [Vec<f64>; 3] {
    let m: Vec<_> = fr.iter().map(Frame::mahalanobis).collect();
    let col = |k: usize| -> Vec<f64> { m.iter().map(|v| [v.0, v.1, v.2][k]).collect() };
    [
        coverage(&col(0), 6, &LEVELS, dof),
        coverage(&col(1), 3, &LEVELS, dof),
        coverage(&col(2), 3, &LEVELS, dof),
    ]
}

impl Summary {
    pub fn of(
        title: &str,
        frames: &[Frame],
        calibrated: Option<&[Frame]>,
        constant: (f64, f64),
        novelty: Option<&[f64]>,
        network: Option<&[Frame]>,
        dof: Option<f64>,
    ) -> Summary {
        let network = network.filter(|n| n.len() == frames.len());
        let net_spread: Option<(Vec<f64>, Vec<f64>)> =
            network.map(|n| n.iter().map(Frame::spread).unzip());
        let (st, sr): (Vec<f64>, Vec<f64>) = frames.iter().map(Frame::spread).unzip();
        let te: Vec<f64> = frames.iter().map(|f| f.t_err).collect();
        let re: Vec<f64> = frames.iter().map(|f| f.r_err).collect();
        let sparse_t = sparsification(&st, &te, &KEPT);
        let sparse_r = sparsification(&sr, &re, &KEPT);
        Summary {
            title: title.to_string(),
            frames: frames.len(),
            levels: LEVELS.to_vec(),
            coverage: coverages(frames, None),
            coverage_calibrated: calibrated
                .filter(|c| c.len() == frames.len())
                .map(|c| coverages(c, dof)),
            calibrated_dof: calibrated.and(dof),
            coverage_calibrated_interval: calibrated
                .filter(|c| c.len() == frames.len())
                .map(|c| coverage_intervals(c, &LEVELS, dof)),
            test_fitted: calibrated
                .filter(|c| c.len() == frames.len())
                .and_then(|_| Calibration::fit_with(frames, dof).ok())
                .map(|c| {
                    let fitted: Vec<Frame> = frames.iter().map(|f| c.apply_frame(f)).collect();
                    let [six, _, _] = coverages(&fitted, dof);
                    ((c.scale_rho, c.scale_phi), six)
                }),
            spearman_t: spearman(&st, &te),
            spearman_r: spearman(&sr, &re),
            kept: KEPT.to_vec(),
            ause_t: ause(&sparse_t.0, &sparse_t.1, &KEPT),
            ause_r: ause(&sparse_r.0, &sparse_r.1, &KEPT),
            sparse_t,
            sparse_r,
            constant,
            spearman_interval: Some([
                spearman_interval(&st, &te, BOOT_BLOCK, BOOT_DRAWS, 1),
                spearman_interval(&sr, &re, BOOT_BLOCK, BOOT_DRAWS, 2),
            ]),
            novelty_spearman: novelty
                .filter(|n| n.len() == frames.len() && n.iter().all(|v| v.is_finite()))
                .map(|n| (spearman(n, &te), spearman(n, &re))),
            spearman_network: net_spread
                .as_ref()
                .map(|(a, b)| (spearman(a, &te), spearman(b, &re))),
            spearman_network_interval: net_spread.as_ref().map(|(a, b)| {
                [
                    spearman_interval(a, &te, BOOT_BLOCK, BOOT_DRAWS, 1),
                    spearman_interval(b, &re, BOOT_BLOCK, BOOT_DRAWS, 2),
                ]
            }),
        }
    }

    /// The Markdown section: calibration table, Spearman, sparsification with AUSE.
    pub fn markdown(&self) -> String {
        let n = self.frames;
        let mut s = format!("#### {}: {n} test frames\n\n", self.title);
        let cal = self.coverage_calibrated.is_some();
        s.push_str("| nominal p | 6-D (χ²₆) | ρ block (χ²₃) | φ block (χ²₃) |");
        if cal {
            match self.calibrated_dof {
                Some(nu) => s.push_str(&format!(
                    " 6-D calibrated (t, {nu} dof) | ρ calibrated (t) | φ calibrated (t) |"
                )),
                None => s.push_str(" 6-D calibrated | ρ calibrated | φ calibrated |"),
            }
        }
        s.push('\n');
        s.push_str(if cal {
            "|---|---|---|---|---|---|---|\n"
        } else {
            "|---|---|---|---|\n"
        });
        let cols: Vec<&Vec<f64>> = self
            .coverage
            .iter()
            .chain(self.coverage_calibrated.iter().flatten())
            .collect();
        for (i, &p) in self.levels.iter().enumerate() {
            s.push_str(&format!("| {} |", pct(p)));
            for c in &cols {
                s.push_str(&format!(" {} |", pct(c[i])));
            }
            s.push('\n');
        }
        s.push_str("| verdict |");
        for c in &cols {
            s.push_str(&format!(" {} |", verdict(c, &self.levels, n)));
        }
        s.push_str("\n\n");
        if let Some(iv) = &self.coverage_calibrated_interval {
            let parts: Vec<String> = self
                .levels
                .iter()
                .zip(iv)
                .map(|(&p, &(lo, hi))| format!("{}: [{}, {}]", pct(p), pct(lo), pct(hi)))
                .collect();
            s.push_str(&format!(
                "95 % intervals of the calibrated 6-D coverage (block bootstrap as below): {}.\n\n",
                parts.join(", ")
            ));
        }
        if let Some(((a, b), six)) = &self.test_fitted {
            let parts: Vec<String> = self
                .levels
                .iter()
                .zip(six)
                .map(|(&p, &c)| format!("{}: {}", pct(p), pct(c)))
                .collect();
            s.push_str(&format!(
                "Diagnostic, from these test frames' own errors (not a calibration): scaled as a \
                 maximum-likelihood fit on them would choose{} (Σ_ρρ × {a:.3}, Σ_φφ × {b:.3}), the \
                 6-D coverage would be {}. What the calibrated column misses beyond this, the \
                 held-out frames' scales got wrong for this split; what this misses, no scale per \
                 block can fix.\n\n",
                match self.calibrated_dof {
                    Some(nu) => format!(" under the same Student-t ({nu} dof)"),
                    None => String::new(),
                },
                parts.join(", ")
            ));
        }
        let which = if self.spearman_network.is_some() {
            "predictive Σ (network's Σ + novelty terms)"
        } else {
            "network's own Σ"
        };
        s.push_str(&format!(
            "Spearman ρ ({which}, before calibration): √tr Σ_ρρ vs translation error \
             **{:.3}**, √tr Σ_φφ vs rotation error **{:.3}**.\n\n",
            self.spearman_t, self.spearman_r
        ));
        if let Some([(tl, th), (rl, rh)]) = self.spearman_interval {
            s.push_str(&format!(
                "95 % intervals (block bootstrap over the test frames in recording order, blocks \
                 of {BOOT_BLOCK} frames, {BOOT_DRAWS} draws): translation [{tl:.3}, {th:.3}], \
                 rotation [{rl:.3}, {rh:.3}].\n\n"
            ));
        }
        if let Some((nt, nr)) = self.spearman_network {
            s.push_str(&format!(
                "The network's Σ alone: translation **{nt:.3}**, rotation **{nr:.3}**"
            ));
            if let Some([(tl, th), (rl, rh)]) = self.spearman_network_interval {
                s.push_str(&format!(
                    " (95 % intervals [{tl:.3}, {th:.3}] and [{rl:.3}, {rh:.3}])"
                ));
            }
            s.push_str(".\n\n");
        }
        if let Some((nt, nr)) = self.novelty_spearman {
            s.push_str(&format!(
                "Reference, from the true pose (no image predictor sees it): each frame's distance to \
                 its nearest training frame (m and ° over the constant predictor's median errors) vs \
                 translation error {nt:.3}, vs rotation error {nr:.3}.\n\n"
            ));
        }
        s.push_str(
            "| most certain | median t (m) | oracle t (m) | median r (°) | oracle r (°) |\n",
        );
        s.push_str("|---|---|---|---|---|\n");
        for i in 0..self.kept.len() {
            s.push_str(&format!(
                "| {:.0} % | {:.3} | {:.3} | {:.2} | {:.2} |\n",
                100.0 * self.kept[i],
                self.sparse_t.0[i],
                self.sparse_t.1[i],
                self.sparse_r.0[i],
                self.sparse_r.1[i]
            ));
        }
        s.push_str(&format!(
            "| AUSE | {:.3} m | | {:.2}° | |\n| constant mean-pose predictor (all frames) | {:.3} | | \
             {:.2} | |\n\n",
            self.ause_t, self.ause_r, self.constant.0, self.constant.1
        ));
        s
    }
}

/// `eval --uncertainty`: calibration, ranking and sparsification of each lie-full run on its
/// test split, per scene and overall, as Markdown. With `calibrate`, first fits the per-block
/// scale on the run's held-out training frames and stores it (with the test split's top-decile
/// spreads, for `predict`) in the checkpoint.
pub fn report(
    runs: &[std::path::PathBuf],
    data_dir: Option<&std::path::Path>,
    scenes: &[String],
    calibrate: bool,
    dof: Option<f64>,
) -> Result<String> {
    use crate::data::{load_split, Split};
    let mut md = String::new();
    for run in runs {
        let mut r = crate::eval::restore(run)?;
        let name = format!("{} ({}, {} ep)", r.cfg.loss, run.display(), r.epoch);
        if r.loss.name() != "lie-full" {
            md.push_str(&format!(
                "### {name}\n\nNo uncertainty to evaluate: `{}` predicts a pose only; `lie-full` is the loss \
                 that predicts a covariance.\n\n",
                r.loss.name()
            ));
            continue;
        }
        let dir = data_dir
            .map(std::path::Path::to_path_buf)
            .unwrap_or(r.cfg.data.clone());
        let sc = if scenes.is_empty() {
            r.cfg.scenes.clone()
        } else {
            scenes.to_vec()
        };
        let (train, held) = holdout_split(
            load_split(&dir, &sc, Split::Train)?,
            r.cfg.calib_holdout,
            r.cfg.calib_holdout_blocks,
        )?;
        // One read of the test split: `test[i]` is the frame of `test_samples[i]`.
        let test_samples = load_split(&dir, &sc, Split::Test)?;
        let held_ids: Vec<(u32, u32)> = held.iter().map(|s| (s.seq, s.frame)).collect();
        let (test_net, test_feats) = frames_of(&mut r, test_samples.clone())?;
        // The novelty term needs the held-out frames (to put ν on their scale) and the training
        // frames' features, from this run's own split: computed here unless stored.
        let mut novelty_note = None;
        let (nov, held_frames) = if held.is_empty() {
            novelty_note = Some(
                "No feature-novelty term: the run kept no training frames out (`train --holdout 0.2`), \
                 so Σ is the network's alone.",
            );
            (None, None)
        } else if let Some(n) = r.novelty.take().filter(|n| !calibrate && n.has_poses()) {
            // Stored by `--calibrate` from this checkpoint's weights and split: no pass over the
            // training frames needed. (A bank stored without its poses is refitted, so the Σ
            // scored is the current one.)
            (Some(n), None)
        } else {
            let (held_net, held_feats) = frames_of(&mut r, held)?;
            let (_, train_feats) = frames_of(&mut r, train.clone())?;
            let sig: Vec<Matrix6<f64>> = held_net.iter().map(|f| f.sigma).collect();
            let poses: Vec<Pose> = train.iter().map(|s| s.pose).collect();
            let nov = FeatureNovelty::fit(&train_feats, &poses, &held_feats, &sig, NOVELTY_K)
                .map_err(|e| anyhow::anyhow!("{}: {e}", run.display()))?;
            (Some(nov), Some((held_net, held_feats)))
        };
        let test = match &nov {
            Some(n) => with_novelty(&test_net, &test_feats, n),
            None => test_net.clone(),
        };
        if calibrate {
            let Some((held_net, held_feats)) = &held_frames else {
                bail!(
                    "{}: the run kept no training frames out (train it with --holdout 0.2 to calibrate)",
                    run.display()
                );
            };
            let mut c = match &nov {
                Some(n) => Calibration {
                    with_novelty: true,
                    with_neighbours: n.has_poses(),
                    ..Calibration::fit_with(&with_novelty(held_net, held_feats, n), dof)?
                },
                None => Calibration::fit_with(held_net, dof)?,
            };
            let (mut st, mut sr): (Vec<f64>, Vec<f64>) = c
                .calibrated(&test_net, &test_feats, nov.as_ref())
                .iter()
                .map(Frame::spread)
                .unzip();
            c.top_decile = Some((p90(&mut st), p90(&mut sr)));
            let file = if run.is_dir() {
                run.join("checkpoint.safetensors")
            } else {
                run.clone()
            };
            let mut ck = crate::io::Checkpoint::load(&file)?;
            ck.extra
                .insert(CHECKPOINT_KEY.into(), serde_json::to_string(&c)?);
            if let Some(n) = &nov {
                n.store(&mut ck)?;
            }
            ck.save(&file)?;
            r.calibration = Some(c);
        } else if r.calibration.is_some_and(|c| {
            c.with_novelty != nov.is_some()
                || c.with_neighbours != nov.as_ref().is_some_and(FeatureNovelty::has_poses)
        }) {
            // A calibration fitted with (without) the novelty term scales a different Σ than
            // the one scored here; it is not used until `--calibrate` fits it again.
            r.calibration = None;
            novelty_note = Some(
                "The stored calibration was fitted on a different Σ (an older `--calibrate`); run \
                 `--calibrate` again to fit it on this one.",
            );
        }
        let calibrated: Option<Vec<Frame>> = r
            .calibration
            .as_ref()
            .map(|c| c.calibrated(&test_net, &test_feats, nov.as_ref()));
        md.push_str(&format!("### {name}\n\n"));
        match &r.calibration {
            Some(c) => md.push_str(&format!(
                "Calibration (maximum likelihood on {} held-out training frames, {}, stored in the \
                 checkpoint): {}Σ_ρρ × {:.3}, Σ_φφ × {:.3}, cross block × {:.3}.\n\n",
                c.frames,
                match c.dof {
                    Some(nu) => format!(
                        "δ as a Student-t with {nu} degrees of freedom and this scale matrix, so \
                         the calibrated regions are its own"
                    ),
                    None => "δ as a Gaussian".to_string(),
                },
                if c.with_novelty {
                    "predictive "
                } else {
                    ""
                },
                c.scale_rho,
                c.scale_phi,
                (c.scale_rho * c.scale_phi).sqrt()
            )),
            None => md
                .push_str("No calibration stored (`eval --uncertainty --calibrate` fits one).\n\n"),
        }
        if let Some(note) = novelty_note {
            md.push_str(&format!("{note}\n\n"));
        }
        if let Some(n) = &nov {
            md.push_str(&format!(
                "Predictive Σ = network's Σ + ν²·Σ̄{}: ν is each frame's mean feature distance to its {} \
                 nearest of {} training frames over the median of {} held-out frames ({:.3}), Σ̄ the \
                 network's mean Σ on those{} (`FeatureNovelty` in `src/uncertainty.rs`).\n\n",
                if n.has_poses() { " + M" } else { "" },
                n.meta.k,
                n.bank.len() / n.dim,
                n.meta.held_frames,
                n.meta.scale,
                match (n.has_poses(), n.meta.kernel) {
                    (false, _) => String::new(),
                    (true, None) => ", M the second moment of those neighbours' true poses about the \
                                     predicted pose"
                        .to_string(),
                    (true, Some(c)) => format!(
                        ", M the second moment of the training frames' true poses about the \
                         predicted pose, each weighted by exp(−½((d − d_min)/h)²) in its feature \
                         distance d (h = {c} × {:.3})",
                        n.meta.scale
                    ),
                }
            ));
        }
        // The same constant predictor as `eval`'s and the training log's: each scene predicted
        // by its own training frames' mean pose (chordal L2 mean rotation).
        let (const_t, const_r, const_scenes) =
            crate::baseline::constant_errors(&train, &test_samples);
        let novelty = crate::baseline::novelty(&train, &test_samples, &const_scenes);
        let cal_dof = r.calibration.as_ref().and_then(|c| c.dof);
        let mut by_scene: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
        for (i, f) in test.iter().enumerate() {
            by_scene.entry(f.scene.as_str()).or_default().push(i);
        }
        for (scene, idx) in &by_scene {
            let owned: Vec<Frame> = idx.iter().map(|&i| test[i].clone()).collect();
            let owned_net: Vec<Frame> = idx.iter().map(|&i| test_net[i].clone()).collect();
            let owned_cal: Option<Vec<Frame>> = calibrated
                .as_ref()
                .map(|c| idx.iter().map(|&i| c[i].clone()).collect());
            let nov_ref: Vec<f64> = idx.iter().map(|&i| novelty[i]).collect();
            let sum = Summary::of(
                scene,
                &owned,
                owned_cal.as_deref(),
                const_scenes[*scene],
                Some(&nov_ref),
                nov.is_some().then_some(&owned_net[..]),
                cal_dof,
            );
            md.push_str(&sum.markdown());
            let scored = owned_cal.as_deref().unwrap_or(&owned);
            let seqs: Vec<u32> = idx.iter().map(|&i| test_samples[i].seq).collect();
            md.push_str(&recordings_markdown(
                &by_recording(scored, &seqs, owned_cal.as_ref().and(cal_dof)),
                owned_cal.is_some(),
            ));
        }
        let overall = Summary::of(
            "all scenes",
            &test,
            calibrated.as_deref(),
            (const_t, const_r),
            Some(&novelty),
            nov.is_some().then_some(&test_net[..]),
            cal_dof,
        );
        if by_scene.len() > 1 {
            md.push_str(&overall.markdown());
        }
        if run.is_dir() {
            let scored = calibrated.as_deref().unwrap_or(&test);
            let nus: Vec<Option<f64>> = test_feats
                .iter()
                .map(|x| nov.as_ref().map(|n| n.nu(x)))
                .collect();
            let mut rows: Vec<FrameRow> = (0..test.len())
                .map(|i| FrameRow {
                    split: "test",
                    net: &test_net[i],
                    nu: nus[i],
                    scored: &scored[i],
                    seq: test_samples[i].seq,
                    frame: test_samples[i].frame,
                })
                .collect();
            // The held-out frames, when this run computed them (`--calibrate`, or no stored term).
            let held_scored: Option<(Vec<Frame>, Vec<f64>)> =
                held_frames.as_ref().zip(nov.as_ref()).map(|((hn, hf), n)| {
                    let fr = match &r.calibration {
                        Some(c) => c.calibrated(hn, hf, Some(n)),
                        None => with_novelty(hn, hf, n),
                    };
                    (fr, hf.iter().map(|x| n.nu(x)).collect())
                });
            if let (Some((hn, _)), Some((hs, hnu))) = (&held_frames, &held_scored) {
                rows.extend((0..hn.len()).map(|i| FrameRow {
                    split: "held-out",
                    net: &hn[i],
                    nu: Some(hnu[i]),
                    scored: &hs[i],
                    seq: held_ids[i].0,
                    frame: held_ids[i].1,
                }));
            }
            write_frames_csv(&run.join(FRAMES_FILE), &rows)?;
            let json = serde_json::to_string_pretty(&overall)?;
            crate::io::write_atomic(&run.join(SUMMARY_FILE), |w| {
                Ok(w.write_all(json.as_bytes())?)
            })?;
        }
    }
    Ok(md)
}

/// `predict`'s uncertainty fields for one image: Σ (calibrated when a calibration is stored),
/// per-axis 1σ in metres and degrees, the spreads `√tr Σ_ρρ` (m) and `√tr Σ_φφ` (°), and, when
/// the calibration recorded the test split's top decile, whether this frame is in it.
pub fn describe_covariance(
    j: &mut serde_json::Value,
    sigma: &[[f64; 6]; 6],
    cal: Option<&Calibration>,
) {
    let s = cal.map(|c| c.apply(sigma)).unwrap_or(*sigma);
    let sd: Vec<f64> = (0..6).map(|i| s[i][i].max(0.0).sqrt()).collect();
    let spread_t = (s[0][0] + s[1][1] + s[2][2]).max(0.0).sqrt();
    let spread_r = (s[3][3] + s[4][4] + s[5][5]).max(0.0).sqrt();
    j["covariance_rho_phi"] = serde_json::json!(s);
    j["covariance_calibrated"] = serde_json::json!(cal.is_some());
    // With a Student-t calibration Σ is the t's scale matrix: the p-region of the 6-D pose is
    // δᵀΣ⁻¹δ ≤ 6·F⁻¹(p; 6, ν), which `region_quantile` gives.
    match cal.and_then(|c| c.dof) {
        Some(nu) => {
            j["distribution"] = serde_json::json!("student-t");
            j["dof"] = serde_json::json!(nu);
        }
        None => j["distribution"] = serde_json::json!("gaussian"),
    }
    j["sigma_translation_m"] = serde_json::json!(&sd[..3]);
    j["sigma_rotation_deg"] =
        serde_json::json!(sd[3..].iter().map(|v| v.to_degrees()).collect::<Vec<_>>());
    j["spread_translation_m"] = serde_json::json!(spread_t);
    j["spread_rotation_deg"] = serde_json::json!(spread_r.to_degrees());
    if let Some((t90, r90)) = cal.and_then(|c| c.top_decile) {
        j["uncertain_top_decile"] = serde_json::json!(spread_t > t90 || spread_r > r90);
    }
}

// ---------------------------------------------------------------------------------------------
// Figures (`report`): reliability diagram and sparsification curves, SVG through plotters.

fn plot_err<E: std::fmt::Debug>(what: &Path) -> impl FnOnce(E) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{}: cannot draw: {e:?}", what.display())
}

/// Observed against nominal coverage (6-D, ρ, φ; calibrated 6-D when stored) with the diagonal.
pub fn reliability_svg(s: &Summary, file: &Path) -> Result<()> {
    use plotters::prelude::*;
    crate::report::figure_font()?;
    let root = SVGBackend::new(file, (560, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(file))?;
    let mut ch = ChartBuilder::on(&root)
        .caption(
            format!("Reliability: {} ({} frames)", s.title, s.frames),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..1.0f64, 0.0..1.0f64)
        .map_err(plot_err(file))?;
    ch.configure_mesh()
        .x_desc("nominal coverage p")
        .y_desc("observed share inside the p-region")
        .draw()
        .map_err(plot_err(file))?;
    ch.draw_series(LineSeries::new([(0.0, 0.0), (1.0, 1.0)], BLACK.mix(0.4)))
        .map_err(plot_err(file))?
        .label("ideal")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.mix(0.4)));
    let mut series: Vec<(&str, &Vec<f64>, RGBColor)> = vec![
        ("6-D (χ²₆)", &s.coverage[0], RGBColor(31, 119, 180)),
        ("ρ block (χ²₃)", &s.coverage[1], RGBColor(44, 160, 44)),
        ("φ block (χ²₃)", &s.coverage[2], RGBColor(214, 39, 40)),
    ];
    if let Some(c) = &s.coverage_calibrated {
        series.push(("6-D calibrated", &c[0], RGBColor(255, 127, 14)));
    }
    for (name, cov, col) in series {
        let pts: Vec<(f64, f64)> = s.levels.iter().copied().zip(cov.iter().copied()).collect();
        ch.draw_series(LineSeries::new(pts.clone(), col.stroke_width(2)))
            .map_err(plot_err(file))?
            .label(name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
        ch.draw_series(pts.into_iter().map(|p| Circle::new(p, 4, col.filled())))
            .map_err(plot_err(file))?;
    }
    ch.configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err(file))?;
    root.present().map_err(plot_err(file))?;
    Ok(())
}

/// Median error of the most-certain share of frames, by predicted spread and by the oracle,
/// translation and rotation side by side, with the constant predictor's median as a line.
pub fn sparsification_svg(s: &Summary, file: &Path) -> Result<()> {
    use plotters::prelude::*;
    crate::report::figure_font()?;
    let root = SVGBackend::new(file, (1000, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(file))?;
    let panels = root.split_evenly((1, 2));
    let parts = [
        (
            "translation",
            "median error (m)",
            &s.sparse_t,
            s.constant.0,
            s.ause_t,
        ),
        (
            "rotation",
            "median error (°)",
            &s.sparse_r,
            s.constant.1,
            s.ause_r,
        ),
    ];
    for (area, (what, ylab, (curve, oracle), constant, ause)) in panels.iter().zip(parts) {
        let ymax = curve
            .iter()
            .chain(oracle.iter())
            .chain([&constant])
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max)
            * 1.1;
        let mut ch = ChartBuilder::on(area)
            .caption(
                format!("Sparsification, {what} (AUSE {ause:.3})"),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..100.0f64, 0.0..ymax.max(1e-9))
            .map_err(plot_err(file))?;
        ch.configure_mesh()
            .x_desc("most certain frames kept (%)")
            .y_desc(ylab)
            .draw()
            .map_err(plot_err(file))?;
        let xs: Vec<f64> = s.kept.iter().map(|k| 100.0 * k).collect();
        let lines = [
            ("by predicted spread", curve, RGBColor(31, 119, 180)),
            ("oracle (by true error)", oracle, RGBColor(44, 160, 44)),
        ];
        for (name, ys, col) in lines {
            ch.draw_series(LineSeries::new(
                xs.iter().copied().zip(ys.iter().copied()),
                col.stroke_width(2),
            ))
            .map_err(plot_err(file))?
            .label(name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
        }
        ch.draw_series(LineSeries::new(
            [(0.0, constant), (100.0, constant)],
            BLACK.mix(0.5),
        ))
        .map_err(plot_err(file))?
        .label("constant mean-pose predictor")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.mix(0.5)));
        ch.configure_series_labels()
            .position(SeriesLabelPosition::LowerLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(plot_err(file))?;
    }
    root.present().map_err(plot_err(file))?;
    Ok(())
}

/// For each run folder holding `uncertainty.json`: `OUT/reliability-RUN.svg` and
/// `OUT/sparsification-RUN.svg`. Runs without it are skipped.
pub fn figures(runs: &[PathBuf], out: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for run in runs {
        let f = run.join(SUMMARY_FILE);
        if !f.exists() {
            continue;
        }
        let text = std::fs::read_to_string(&f)
            .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", f.display()))?;
        let s: Summary = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: invalid uncertainty summary: {e}", f.display()))?;
        let name = run
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| "run".into());
        let rel = out.join(format!("reliability-{name}.svg"));
        reliability_svg(&s, &rel)?;
        let sp = out.join(format!("sparsification-{name}.svg"));
        sparsification_svg(&s, &sp)?;
        files.extend([rel, sp]);
    }
    Ok(files)
}
