//! The covariance of `train --calibrate-folds`: which Σ to calibrate and its scales, chosen and
//! fitted on whole held-out recordings, each scored by the fold model that never saw it.
//!
//! Five Σ ([`FoldSigma`]):
//! - the network's Σ alone, scaled per block (`D_c Σ_net D_c`);
//! - with the feature-novelty term, `D_c (Σ_net + ν² D_w Σ̄ D_w) D_c`: ν from
//!   [`super::FeatureNovelty::fit_on_bank`] (its scale set between the model's own training
//!   recordings, so each fold model and the final model measure it alike), Σ̄ the model's mean
//!   Σ over its training frames, and `w = (w_ρ, w_φ)` how much of each block the novelty carries;
//! - with the neighbour term as well, `D_c (Σ_net + ν² D_w Σ̄ D_w + M) D_c`: M the second moment
//!   of the look-alike training frames' poses about the prediction
//!   ([`super::FeatureNovelty::neighbour_moment`]), already in m² and rad², so unweighted;
//! - the image-novelty Σ, `D_c D(η) C D(η) D_c` ([`super::image`]): η how unlike every training
//!   thumbnail the frame is, C and the exponents of `D(η)` fitted on the held-out recordings,
//!   the network's Σ left out.
//! - the image-novelty Σ with the neighbour term, `D_c (D(η) C D(η) + M) D_c`: novelty and
//!   look-alike places together (on hand-held scans the neighbour term fits the held-out
//!   recordings best and η ranks them best), M's share fitted with C.
//!
//! Each with δ as a Gaussian or as a multivariate Student-t of [`FOLD_TAILS`] degrees of
//! freedom (errors on new recordings are heavier-tailed than Σ). The novelty weights are
//! maximum-likelihood fits under the Gaussian, the image Σ's C and the scales under the
//! candidate's own distribution, all on the held-out recordings. The candidate kept is the one with the lowest
//! negative log-likelihood on recordings that neither its network nor its fit saw (leave one
//! fold out: fit on the other folds' frames, score this fold's), so the choice is made on
//! held-out recordings and never on test frames.

use super::calibration::Calibration;
use super::distributions::ln_gamma;
use super::error::{Result, UncertaintyError};
use super::frame::Frame;
use super::image::{image_sigma, ETA_FLOOR};
use nalgebra::{Matrix6, Vector6};

/// δ's distributions tried: Gaussian (None), then Student-t of these degrees of freedom.
pub const FOLD_TAILS: [Option<f64>; 4] = [None, Some(4.0), Some(8.0), Some(16.0)];
/// The exponents `p_ρ`, `p_φ` of the image-novelty Σ tried (each block's spread grows as
/// `η^{p/2}`). All positive: the term is there to follow novelty; a constant Σ is no candidate.
pub const IMAGE_EXPONENTS: [f64; 5] = [0.5, 1.0, 1.5, 2.0, 3.0];

/// One fold's held-out recordings as its fold model scores them.
#[derive(Clone, Debug)]
pub struct FoldScores {
    /// The network's own Σ, δ and errors of each frame.
    pub frames: Vec<Frame>,
    /// Each frame's ν under the fold model's bank ([`super::FeatureNovelty::nu`]).
    pub nu: Vec<f64>,
    /// The fold model's mean Σ over its training frames (unweighted).
    pub sigma_bar: Matrix6<f64>,
    /// Each frame's neighbour moment M under the fold model's bank; empty when the bank has no
    /// poses (then the [`FoldSigma::Neighbours`] candidate is not tried).
    pub m: Vec<Matrix6<f64>>,
    /// Each frame's image novelty η against the fold model's training thumbnails
    /// ([`super::ImageNovelty::eta`]); empty: the [`FoldSigma::Image`] candidate is not tried.
    pub eta: Vec<f64>,
}

/// Which Σ a candidate calibrates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FoldSigma {
    /// The network's Σ alone.
    Network,
    /// `Σ_net + ν² D_w Σ̄ D_w`.
    Novelty,
    /// `Σ_net + ν² D_w Σ̄ D_w + M`.
    Neighbours,
    /// `D(η) C D(η)`.
    Image,
    /// `D(η) C D(η) + M`.
    ImageNeighbours,
}

/// What a candidate fits besides the scales: nothing (the network's Σ), the novelty weights,
/// or the image-novelty Σ's exponents and C.
// The image fit's C makes it 300 bytes; a fold fit holds a handful at a time.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FoldFit {
    None,
    Weights(f64, f64),
    Image {
        exponents: (f64, f64),
        c: Matrix6<f64>,
    },
}

impl FoldSigma {
    /// In the order tried.
    pub const ALL: [FoldSigma; 5] = [
        FoldSigma::Network,
        FoldSigma::Novelty,
        FoldSigma::Neighbours,
        FoldSigma::Image,
        FoldSigma::ImageNeighbours,
    ];

    /// The Σ a stored calibration scales.
    pub fn of(c: &Calibration) -> FoldSigma {
        match (c.with_image, c.with_novelty, c.with_neighbours) {
            (true, _, true) => FoldSigma::ImageNeighbours,
            (true, _, false) => FoldSigma::Image,
            (false, false, _) => FoldSigma::Network,
            (false, true, false) => FoldSigma::Novelty,
            (false, true, true) => FoldSigma::Neighbours,
        }
    }

    /// Its words in `train`'s and `eval`'s output.
    pub fn describe(self) -> &'static str {
        match self {
            FoldSigma::Network => "the network's Σ alone",
            FoldSigma::Novelty => "the novelty term",
            FoldSigma::Neighbours => "the novelty and neighbour terms",
            FoldSigma::Image => "the image-novelty Σ",
            FoldSigma::ImageNeighbours => "the image-novelty Σ and the neighbour term",
        }
    }

    /// Whether this Σ is the image-novelty one (with or without M).
    pub fn is_image(self) -> bool {
        matches!(self, FoldSigma::Image | FoldSigma::ImageNeighbours)
    }
}

/// One candidate's mean negative log-likelihood per frame on the left-out folds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    pub sigma: FoldSigma,
    /// Student-t degrees of freedom; None: Gaussian.
    pub dof: Option<f64>,
    /// The image Σ's C fitted under the Student-t `dof` (EM) rather than as the Gaussian
    /// second moment with the t's scales on top; false for the other Σ. Both are tried: a
    /// Gaussian C is stretched by the largest errors, a t's C follows the bulk, and which
    /// carries to recordings the fit did not see differs between scenes.
    pub c_tail: bool,
    pub nll: f64,
}

/// What [`choose`] kept, with the evidence.
#[derive(Clone, Debug)]
pub struct FoldChoice {
    /// The scales fitted on every fold's frames; `with_novelty` and `dof` as chosen.
    pub calibration: Calibration,
    /// The Σ kept.
    pub sigma: FoldSigma,
    /// `(w_ρ, w_φ)` of the novelty term when it is kept.
    pub weights: Option<(f64, f64)>,
    /// The exponents and C of the image-novelty Σ when it is kept.
    pub image: Option<((f64, f64), Matrix6<f64>)>,
    /// Every candidate tried: each Σ of [`FoldSigma::ALL`] (with neighbours only where every
    /// fold has them) with each tail of [`FOLD_TAILS`].
    pub candidates: Vec<Candidate>,
    /// The held-out frames under the kept Σ, calibrated.
    pub scored: Vec<Frame>,
    /// Per fold, its frames under the kept Σ and tail with the novelty weights and scales
    /// fitted on the *other* folds' frames alone (those the choice scored it with): each fold's recordings met as a new scene's
    /// would be, so their coverage shows how far it can move between sets of recordings.
    pub left_out_scored: Vec<Vec<Frame>>,
}

/// The frames of `f` under `Σ_net + ν² D_w Σ̄ D_w` (`w` None: `Σ_net`), plus M with
/// `neighbours`.
pub fn predictive(f: &FoldScores, w: Option<(f64, f64)>, neighbours: bool) -> Vec<Frame> {
    let Some((wr, wp)) = w else {
        return f.frames.clone();
    };
    let d = |i: usize| if i < 3 { wr.sqrt() } else { wp.sqrt() };
    let bar = Matrix6::from_fn(|i, j| d(i) * f.sigma_bar[(i, j)] * d(j));
    f.frames
        .iter()
        .zip(&f.nu)
        .enumerate()
        .map(|(i, (fr, &nu))| {
            let m = if neighbours { f.m[i] } else { Matrix6::zeros() };
            Frame {
                sigma: fr.sigma + bar * (nu * nu) + m,
                ..fr.clone()
            }
        })
        .collect()
}

/// The frames of `f` under the image-novelty Σ `D(η) C D(η)`, plus M with `neighbours`.
pub fn image_frames(
    f: &FoldScores,
    exponents: (f64, f64),
    c: &Matrix6<f64>,
    neighbours: bool,
) -> Vec<Frame> {
    f.frames
        .iter()
        .zip(&f.eta)
        .enumerate()
        .map(|(i, (fr, &eta))| Frame {
            sigma: image_sigma(eta, exponents, c)
                + if neighbours { f.m[i] } else { Matrix6::zeros() },
            ..fr.clone()
        })
        .collect()
}

/// The frames of `f` under the Σ `kind` with what was fitted for it.
fn under(f: &FoldScores, kind: FoldSigma, fit: FoldFit) -> Vec<Frame> {
    match (kind, fit) {
        (FoldSigma::Network, _) => predictive(f, None, false),
        (FoldSigma::Novelty, FoldFit::Weights(a, b)) => predictive(f, Some((a, b)), false),
        (FoldSigma::Neighbours, FoldFit::Weights(a, b)) => predictive(f, Some((a, b)), true),
        (FoldSigma::Image, FoldFit::Image { exponents, c }) => {
            image_frames(f, exponents, &c, false)
        }
        (FoldSigma::ImageNeighbours, FoldFit::Image { exponents, c }) => {
            image_frames(f, exponents, &c, true)
        }
        (k, fit) => unreachable!("the Σ {k:?} with the fit {fit:?}"),
    }
}

/// The image-novelty Σ's exponents and C fitted on `folds` by profile likelihood under δ's
/// distribution `dof` (None: Gaussian): for each pair of [`IMAGE_EXPONENTS`], C is the maximum-
/// likelihood scale matrix of `z = D(η)⁻¹δ` (its second moment for the Gaussian; for the
/// Student-t, EM: each round weights frame i by `(ν + 6) / (ν + zᵢᵀC⁻¹zᵢ)`), and the pair with
/// the lowest NLL is kept. C is fitted under the candidate's own tail because it is the whole
/// scale matrix here: a Gaussian C is stretched by the few largest errors, which two scales per
/// block cannot undo.
fn fit_image(folds: &[&FoldScores], dof: Option<f64>, neighbours: bool) -> Result<FoldFit> {
    if neighbours {
        return fit_image_m(folds, dof);
    }
    let mut best: Option<(f64, FoldFit)> = None;
    for &pr in &IMAGE_EXPONENTS {
        for &pp in &IMAGE_EXPONENTS {
            let mut zs = Vec::new();
            let mut logdet_d = 0.0;
            for f in folds {
                for (fr, &eta) in f.frames.iter().zip(&f.eta) {
                    let e = eta.max(ETA_FLOOR);
                    let (dr, dp) = (e.powf(0.5 * pr), e.powf(0.5 * pp));
                    zs.push(Vector6::from_fn(|i, _| {
                        fr.delta[i] / if i < 3 { dr } else { dp }
                    }));
                    logdet_d += 3.0 * (pr + pp) * e.ln();
                }
            }
            if zs.is_empty() {
                break;
            }
            let Some((c, nll_z)) = scale_matrix(&zs, dof) else {
                continue;
            };
            let cost = nll_z + 0.5 * logdet_d;
            if best.as_ref().is_none_or(|b| cost < b.0) {
                best = Some((
                    cost,
                    FoldFit::Image {
                        exponents: (pr, pp),
                        c,
                    },
                ));
            }
        }
    }
    best.map(|b| b.1).ok_or_else(|| {
        UncertaintyError::Fit(
            "the held-out recordings' errors give no positive-definite image-novelty Σ".into(),
        )
    })
}

/// The exponents, λ and C of `Σ = D(η) C D(η) + λM` fitted on `folds` by profile likelihood
/// under δ's distribution `dof`, coordinate by coordinate (every EM fit costs a pass per round
/// over the frames): λ from [`M_WEIGHTS`] at the exponents the image Σ alone takes, then the
/// exponents at that λ, then λ again. Returned as `D (C/λ) D + M`: the scales fitted next carry
/// λ, so the stored bank's M needs no weight of its own.
fn fit_image_m(folds: &[&FoldScores], dof: Option<f64>) -> Result<FoldFit> {
    use rayon::prelude::*;
    let FoldFit::Image { exponents, .. } = fit_image(folds, dof, false)? else {
        unreachable!("the image fit");
    };
    type Point = ((f64, f64), f64);
    let best_of = |points: Vec<Point>| {
        points
            .into_par_iter()
            .filter_map(|(p, l)| fit_c_with_m(folds, p, l, dof).map(|(c, cost)| (p, l, c, cost)))
            .min_by(|a, b| a.3.total_cmp(&b.3))
    };
    let lambdas = |p: (f64, f64)| M_WEIGHTS.iter().map(|&l| (p, l)).collect::<Vec<_>>();
    let mut best = best_of(lambdas(exponents));
    if let Some((_, l, ..)) = best {
        let pairs = IMAGE_EXPONENTS
            .iter()
            .flat_map(|&a| IMAGE_EXPONENTS.iter().map(move |&b| ((a, b), l)))
            .collect();
        best = best_of(pairs);
    }
    if let Some((p, ..)) = best.filter(|b| b.0 != exponents) {
        best = best_of(lambdas(p)).or(best);
    }
    let (exponents, lambda, c, _) = best.ok_or_else(|| {
        UncertaintyError::Fit(
            "the held-out recordings' errors give no positive-definite image-novelty Σ with \
             the neighbour term"
                .into(),
        )
    })?;
    Ok(FoldFit::Image {
        exponents,
        c: c / lambda,
    })
}

/// C of `Σᵢ = D(ηᵢ) C D(ηᵢ) + λMᵢ` fitted on `folds` at the exponents `(p_ρ, p_φ)` and weight
/// `lambda` under δ's distribution `dof`, and the frames' NLL under it. λM is known, so this is
/// EM for `δ = D z + e`, `z ~ N(0, C)`, `e ~ N(0, λM)` (each frame's `(z, e)` scaled by a Gamma
/// weight under the Student-t): the E step's `E[z|δ] = C D Σ⁻¹ δ` and
/// `Cov[z|δ] = C − C D Σ⁻¹ D C`, the M step C their mean second moment (the Student-t's
/// weight `(ν + 6)/(ν + δᵀΣ⁻¹δ)` on the mean's part). Each round lowers the NLL and keeps C
/// positive definite. None when some Σᵢ is not positive definite.
fn fit_c_with_m(
    folds: &[&FoldScores],
    (pr, pp): (f64, f64),
    lambda: f64,
    dof: Option<f64>,
) -> Option<(Matrix6<f64>, f64)> {
    let mut rows: Vec<(Vector6<f64>, &Frame, Matrix6<f64>)> = Vec::new();
    for f in folds {
        for (i, (fr, &eta)) in f.frames.iter().zip(&f.eta).enumerate() {
            let e = eta.max(ETA_FLOOR);
            let (dr, dp) = (e.powf(0.5 * pr), e.powf(0.5 * pp));
            let d = Vector6::from_fn(|k, _| if k < 3 { dr } else { dp });
            rows.push((d, fr, f.m[i] * lambda));
        }
    }
    if rows.is_empty() {
        return None;
    }
    let n = rows.len() as f64;
    // Start where M is left out: the second moment of D⁻¹δ.
    let mut c = rows.iter().fold(Matrix6::<f64>::zeros(), |a, (d, fr, _)| {
        let z = fr.delta.component_div(d);
        a + z * z.transpose()
    }) / n;
    let sigma = |c: &Matrix6<f64>, d: &Vector6<f64>, m: &Matrix6<f64>| {
        Matrix6::from_fn(|i, j| d[i] * c[(i, j)] * d[j]) + m
    };
    for _ in 0..EM_ROUNDS {
        let mut next = Matrix6::<f64>::zeros();
        for (d, fr, m) in &rows {
            let x = &fr.delta;
            let ch = sigma(&c, d, m).cholesky()?;
            // C D Σ⁻¹ (D is diagonal): row-scale Σ⁻¹ by D, then C on the left.
            let cd = Matrix6::from_fn(|i, j| c[(i, j)] * d[j]);
            let k = ch.solve(&cd.transpose()).transpose();
            let mu = k * *x;
            let u = match dof {
                None => 1.0,
                Some(nu) => (nu + 6.0) / (nu + x.dot(&ch.solve(x))),
            };
            next += mu * mu.transpose() * u + c - k * cd.transpose();
        }
        next /= n;
        let moved = (next - c).norm() / c.norm();
        c = 0.5 * (next + next.transpose());
        if moved < 1e-6 {
            break;
        }
    }
    let frames: Vec<Frame> = rows
        .iter()
        .map(|(d, fr, m)| Frame {
            sigma: sigma(&c, d, m),
            ..(*fr).clone()
        })
        .collect();
    let (sum, counted) = nll(&frames, dof);
    (counted == frames.len()).then_some((c, sum))
}

/// EM rounds of [`fit_c_with_m`] at most: C then moves by far less than the folds' noise.
const EM_ROUNDS: usize = 50;
/// The weights λ of M tried with the image-novelty Σ (`D C D + λM`): M is a spread of
/// look-alike training poses, not of errors, so how much of it the errors show is fitted.
const M_WEIGHTS: [f64; 6] = [1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125];

/// The maximum-likelihood scale matrix C of the `zs` under a zero-mean Gaussian (`dof` None)
/// or Student-t, and their NLL under it without the constant terms (`Σ ½ln det C + ½zᵀC⁻¹z`
/// or `Σ ½ln det C + (ν+6)/2 · ln(1 + zᵀC⁻¹z/ν)`); None when C is not positive definite.
fn scale_matrix(zs: &[Vector6<f64>], dof: Option<f64>) -> Option<(Matrix6<f64>, f64)> {
    let n = zs.len() as f64;
    let moment = |w: &dyn Fn(&Vector6<f64>) -> f64| {
        zs.iter()
            .fold(Matrix6::<f64>::zeros(), |a, z| a + z * z.transpose() * w(z))
            / n
    };
    let mut c = moment(&|_| 1.0);
    if let Some(nu) = dof {
        // EM never raises the t's NLL; 200 rounds move C by far less than the folds' noise.
        for _ in 0..200 {
            let inv = c.cholesky()?;
            let next = moment(&|z| (nu + 6.0) / (nu + z.dot(&inv.solve(z))));
            let moved = (next - c).norm() / c.norm();
            c = next;
            if moved < 1e-10 {
                break;
            }
        }
    }
    let ch = c.cholesky()?;
    let logdet: f64 = (0..6).map(|i| ch.l()[(i, i)].ln()).sum::<f64>() * 2.0;
    let fit: f64 = zs
        .iter()
        .map(|z| {
            let m = z.dot(&ch.solve(z));
            match dof {
                None => 0.5 * m,
                Some(nu) => 0.5 * (nu + 6.0) * (m / nu).ln_1p(),
            }
        })
        .sum();
    Some((c, 0.5 * n * logdet + fit))
}

/// Sum over `frames` of the negative log-likelihood of δ under Σ — Gaussian
/// (`½δᵀΣ⁻¹δ + ½ln det Σ + 3 ln 2π`) or, with `dof` ν, the 6-D Student-t of scale matrix Σ
/// (`(ν+6)/2 · ln(1 + d²/ν) + ½ln det Σ + 3 ln(νπ) + ln Γ(ν/2) − ln Γ((ν+6)/2)`) — and how many
/// frames counted (those with a positive-definite Σ, as in [`Calibration::fit_with`]).
pub fn nll(frames: &[Frame], dof: Option<f64>) -> (f64, usize) {
    let mut sum = 0.0;
    let mut n = 0;
    for f in frames {
        let Some(c) = f.sigma.cholesky() else {
            continue;
        };
        let logdet: f64 = (0..6).map(|i| c.l()[(i, i)].ln()).sum::<f64>() * 2.0;
        let d2 = f.delta.dot(&c.solve(&f.delta));
        sum += 0.5 * logdet
            + match dof {
                None => 0.5 * d2 + 3.0 * std::f64::consts::TAU.ln(),
                Some(nu) => {
                    0.5 * (nu + 6.0) * (d2 / nu).ln_1p()
                        + 3.0 * (nu * std::f64::consts::PI).ln()
                        + ln_gamma(0.5 * nu)
                        - ln_gamma(0.5 * (nu + 6.0))
                }
            };
        n += 1;
    }
    (sum, n)
}

/// The Gaussian [`nll`].
pub fn gaussian_nll(frames: &[Frame]) -> (f64, usize) {
    nll(frames, None)
}

/// The novelty weights fitted on `folds` by Gaussian profile likelihood over `ln w` (a grid,
/// then a pattern search), each point's scales by [`Calibration::fit`].
fn fit_weights(folds: &[&FoldScores], kind: FoldSigma, dof: Option<f64>) -> Result<FoldFit> {
    match kind {
        FoldSigma::Network => return Ok(FoldFit::None),
        FoldSigma::Image => return fit_image(folds, dof, false),
        FoldSigma::ImageNeighbours => return fit_image(folds, dof, true),
        FoldSigma::Novelty | FoldSigma::Neighbours => {}
    }
    let cost = |lw: (f64, f64)| -> f64 {
        let fr = frames_of(folds, kind, FoldFit::Weights(lw.0.exp(), lw.1.exp()));
        match Calibration::fit(&fr) {
            Ok(c) => {
                let scored: Vec<Frame> = fr.iter().map(|f| c.apply_frame(f)).collect();
                gaussian_nll(&scored).0
            }
            Err(_) => f64::INFINITY,
        }
    };
    // ln w from e^-8 (the novelty term negligible) to e^8 (Σ_net negligible).
    const LIM: f64 = 8.0;
    let mut best = ((0.0, 0.0), f64::INFINITY);
    for i in -8..=8 {
        for j in -8..=8 {
            let p = (f64::from(i), f64::from(j));
            let c = cost(p);
            if c < best.1 {
                best = (p, c);
            }
        }
    }
    let mut step = 0.5;
    while step > 1.0 / 64.0 {
        let mut moved = false;
        for (di, dj) in [(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)] {
            let p = (
                (best.0 .0 + di * step).clamp(-LIM, LIM),
                (best.0 .1 + dj * step).clamp(-LIM, LIM),
            );
            let c = cost(p);
            if c < best.1 {
                best = (p, c);
                moved = true;
            }
        }
        if !moved {
            step *= 0.5;
        }
    }
    if !best.1.is_finite() {
        return Err(UncertaintyError::Fit(
            "no novelty weight gives a finite likelihood on the held-out recordings".into(),
        ));
    }
    Ok(FoldFit::Weights(best.0 .0.exp(), best.0 .1.exp()))
}

/// Every fold's frames under the Σ `kind` with the fit `fit`.
fn frames_of(folds: &[&FoldScores], kind: FoldSigma, fit: FoldFit) -> Vec<Frame> {
    folds.iter().flat_map(|f| under(f, kind, fit)).collect()
}

/// The Σ kinds every fold can give: the neighbour term only where each fold has its M, the
/// image-novelty Σ only where each has its η.
fn kinds(folds: &[FoldScores]) -> Vec<FoldSigma> {
    let has_m = folds.iter().all(|f| f.m.len() == f.frames.len());
    let has_eta = folds.iter().all(|f| f.eta.len() == f.frames.len());
    FoldSigma::ALL
        .into_iter()
        .filter(|&k| match k {
            FoldSigma::Neighbours => has_m,
            FoldSigma::Image => has_eta,
            FoldSigma::ImageNeighbours => has_eta && has_m,
            _ => true,
        })
        .collect()
}

/// Mean NLL per frame of each fold's frames under every candidate fitted on the other folds,
/// in the order of [`choose`]'s `candidates`, and those frames, calibrated so
/// (`[candidate][fold]`).
#[allow(clippy::type_complexity)]
fn left_out(folds: &[FoldScores]) -> Result<(Vec<Candidate>, Vec<Vec<Vec<Frame>>>)> {
    let kinds = kinds(folds);
    let mut cands: Vec<Candidate> = kinds
        .iter()
        .flat_map(|&sigma| {
            FOLD_TAILS.iter().flat_map(move |&dof| {
                let both = sigma.is_image() && dof.is_some();
                [false, true]
                    .into_iter()
                    .filter(move |&t| !t || both)
                    .map(move |c_tail| Candidate {
                        sigma,
                        dof,
                        c_tail,
                        nll: 0.0,
                    })
            })
        })
        .collect();
    let mut counts = vec![0usize; cands.len()];
    let mut scored_by = vec![Vec::with_capacity(folds.len()); cands.len()];
    for j in 0..folds.len() {
        let others: Vec<&FoldScores> = (0..folds.len())
            .filter(|&i| i != j)
            .map(|i| &folds[i])
            .collect();
        // Fitted under the Gaussian once per Σ for every tail; the image Σ's C again under
        // the candidate's own tail where `c_tail`.
        let ws: Vec<(FoldSigma, FoldFit)> = kinds
            .iter()
            .map(|&k| Ok((k, fit_weights(&others, k, None)?)))
            .collect::<Result<_>>()?;
        for ((c, n), by_fold) in cands.iter_mut().zip(&mut counts).zip(&mut scored_by) {
            let w = match c.dof.filter(|_| c.c_tail) {
                Some(dof) => fit_weights(&others, c.sigma, Some(dof))?,
                None => ws.iter().find(|(s, _)| *s == c.sigma).expect("weights").1,
            };
            let cal = Calibration::fit_with(&frames_of(&others, c.sigma, w), c.dof)?;
            let scored: Vec<Frame> = under(&folds[j], c.sigma, w)
                .iter()
                .map(|f| cal.apply_frame(f))
                .collect();
            let (s, m) = nll(&scored, c.dof);
            c.nll += s;
            *n += m;
            by_fold.push(scored);
        }
    }
    for (c, &n) in cands.iter_mut().zip(&counts) {
        if n == 0 {
            return Err(UncertaintyError::Fit(
                "no held-out frame has a positive-definite covariance".into(),
            ));
        }
        c.nll /= n as f64;
    }
    Ok((cands, scored_by))
}

/// The candidate with the lowest left-out NLL, fitted on every fold's frames. Needs at least
/// two folds with frames.
pub fn choose(folds: &[FoldScores]) -> Result<FoldChoice> {
    if folds.len() < 2 || folds.iter().any(|f| f.frames.is_empty()) {
        return Err(UncertaintyError::Fit(format!(
            "choosing the covariance needs at least two folds with held-out frames (got {})",
            folds.iter().filter(|f| !f.frames.is_empty()).count()
        )));
    }
    if folds.iter().any(|f| f.nu.len() != f.frames.len()) {
        return Err(UncertaintyError::Fit(
            "fold scores: one ν per frame expected".into(),
        ));
    }
    if folds
        .iter()
        .any(|f| !f.m.is_empty() && f.m.len() != f.frames.len())
    {
        return Err(UncertaintyError::Fit(
            "fold scores: one neighbour moment per frame expected".into(),
        ));
    }
    if folds
        .iter()
        .any(|f| !f.eta.is_empty() && f.eta.len() != f.frames.len())
    {
        return Err(UncertaintyError::Fit(
            "fold scores: one image novelty per frame expected".into(),
        ));
    }
    let (candidates, mut scored_left_out) = left_out(folds)?;
    let (bi, best) = candidates
        .iter()
        .copied()
        .enumerate()
        .min_by(|a, b| a.1.nll.total_cmp(&b.1.nll))
        .expect("candidates");
    let best_of = |sigma: FoldSigma| {
        candidates
            .iter()
            .filter(|c| c.sigma == sigma)
            .map(|c| c.nll)
            .min_by(f64::total_cmp)
    };
    let all: Vec<&FoldScores> = folds.iter().collect();
    let w = fit_weights(&all, best.sigma, best.dof.filter(|_| best.c_tail))?;
    let weights = match w {
        FoldFit::Weights(a, b) => Some((a, b)),
        _ => None,
    };
    let image = match w {
        FoldFit::Image { exponents, c } => Some((exponents, c)),
        _ => None,
    };
    let c = Calibration::fit_with(&frames_of(&all, best.sigma, w), best.dof)?;
    let calibration = Calibration {
        with_novelty: weights.is_some(),
        with_neighbours: matches!(
            best.sigma,
            FoldSigma::Neighbours | FoldSigma::ImageNeighbours
        ),
        with_image: image.is_some(),
        folds: Some(folds.len()),
        fold_nll: Some(FoldSigma::ALL.map(best_of)),
        novelty_weights: weights,
        ..c
    };
    let scored = frames_of(&all, best.sigma, w)
        .iter()
        .map(|f| calibration.apply_frame(f))
        .collect();
    let left_out_scored = scored_left_out.swap_remove(bi);
    Ok(FoldChoice {
        calibration,
        sigma: best.sigma,
        weights,
        image,
        candidates,
        scored,
        left_out_scored,
    })
}
