//! The covariance of `train --calibrate-folds`: which Σ to calibrate and its scales, chosen and
//! fitted on whole held-out recordings, each scored by the fold model that never saw it.
//!
//! Two candidates:
//! - the network's Σ alone, scaled per block (`D_c Σ_net D_c`);
//! - with the feature-novelty term, `D_c (Σ_net + ν² D_w Σ̄ D_w) D_c`: ν from
//!   [`FeatureNovelty::fit_on_bank`] (its scale set between the model's own training
//!   recordings, so each fold model and the final model measure it alike), Σ̄ the model's mean
//!   Σ over its training frames, and `w = (w_ρ, w_φ)` how much of each block the novelty carries.
//!
//! All four numbers are maximum-likelihood fits on the held-out recordings. The candidate kept
//! is the one with the lower Gaussian negative log-likelihood on recordings that neither its
//! network nor its fit saw (leave one fold out: fit on the other folds' frames, score this
//! fold's), so the choice is made on held-out recordings and never on test frames.

use super::calibration::Calibration;
use super::error::{Result, UncertaintyError};
use super::frame::Frame;
use nalgebra::Matrix6;

/// One fold's held-out recordings as its fold model scores them.
#[derive(Clone, Debug)]
pub struct FoldScores {
    /// The network's own Σ, δ and errors of each frame.
    pub frames: Vec<Frame>,
    /// Each frame's ν under the fold model's bank ([`super::FeatureNovelty::nu`]).
    pub nu: Vec<f64>,
    /// The fold model's mean Σ over its training frames (unweighted).
    pub sigma_bar: Matrix6<f64>,
}

/// What [`choose`] kept, with the evidence.
#[derive(Clone, Debug)]
pub struct FoldChoice {
    /// The scales fitted on every fold's frames; `with_novelty` when the novelty term won.
    pub calibration: Calibration,
    /// `(w_ρ, w_φ)` of the novelty term when it won.
    pub weights: Option<(f64, f64)>,
    /// Mean negative log-likelihood per frame on left-out folds: the network's Σ alone, then
    /// with the novelty term (its own weights and scales fitted on the other folds).
    pub lofo_nll: [f64; 2],
    /// The held-out frames under the kept Σ, calibrated.
    pub scored: Vec<Frame>,
}

/// The frames of `f` under `Σ_net + ν² D_w Σ̄ D_w` (`w` None: `Σ_net`).
pub fn predictive(f: &FoldScores, w: Option<(f64, f64)>) -> Vec<Frame> {
    let Some((wr, wp)) = w else {
        return f.frames.clone();
    };
    let d = |i: usize| if i < 3 { wr.sqrt() } else { wp.sqrt() };
    let bar = Matrix6::from_fn(|i, j| d(i) * f.sigma_bar[(i, j)] * d(j));
    f.frames
        .iter()
        .zip(&f.nu)
        .map(|(fr, &nu)| Frame {
            sigma: fr.sigma + bar * (nu * nu),
            ..fr.clone()
        })
        .collect()
}

/// Sum over `frames` of the Gaussian negative log-likelihood of δ under Σ,
/// `½δᵀΣ⁻¹δ + ½ln det Σ + 3 ln 2π`, and how many frames counted (those with a positive-definite
/// Σ, as in [`Calibration::fit_with`]).
pub fn gaussian_nll(frames: &[Frame]) -> (f64, usize) {
    let mut sum = 0.0;
    let mut n = 0;
    for f in frames {
        let Some(c) = f.sigma.cholesky() else {
            continue;
        };
        let logdet: f64 = (0..6).map(|i| c.l()[(i, i)].ln()).sum::<f64>() * 2.0;
        sum += 0.5 * f.delta.dot(&c.solve(&f.delta))
            + 0.5 * logdet
            + 3.0 * (2.0 * std::f64::consts::PI).ln();
        n += 1;
    }
    (sum, n)
}

/// Fitted on `folds`: the scales of the candidate (`novelty`: with its weights, found by
/// profile likelihood over `ln w` — a grid, then a pattern search), and the weights.
fn fit(folds: &[&FoldScores], novelty: bool) -> Result<(Calibration, Option<(f64, f64)>)> {
    let frames_of = |w: Option<(f64, f64)>| -> Vec<Frame> {
        folds.iter().flat_map(|f| predictive(f, w)).collect()
    };
    if !novelty {
        return Ok((Calibration::fit_with(&frames_of(None), None)?, None));
    }
    let cost = |lw: (f64, f64)| -> f64 {
        let fr = frames_of(Some((lw.0.exp(), lw.1.exp())));
        match Calibration::fit_with(&fr, None) {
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
    let w = (best.0 .0.exp(), best.0 .1.exp());
    Ok((Calibration::fit_with(&frames_of(Some(w)), None)?, Some(w)))
}

/// Mean NLL per frame of each fold's frames under the candidate fitted on the other folds.
fn left_out_nll(folds: &[FoldScores], novelty: bool) -> Result<f64> {
    let (mut sum, mut n) = (0.0, 0usize);
    for j in 0..folds.len() {
        let others: Vec<&FoldScores> = (0..folds.len())
            .filter(|&i| i != j)
            .map(|i| &folds[i])
            .collect();
        let (c, w) = fit(&others, novelty)?;
        let scored: Vec<Frame> = predictive(&folds[j], w)
            .iter()
            .map(|f| c.apply_frame(f))
            .collect();
        let (s, m) = gaussian_nll(&scored);
        sum += s;
        n += m;
    }
    if n == 0 {
        return Err(UncertaintyError::Fit(
            "no held-out frame has a positive-definite covariance".into(),
        ));
    }
    Ok(sum / n as f64)
}

/// The candidate with the lower left-out NLL, fitted on every fold's frames. Needs at least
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
    let lofo_nll = [left_out_nll(folds, false)?, left_out_nll(folds, true)?];
    let novelty = lofo_nll[1] < lofo_nll[0];
    let all: Vec<&FoldScores> = folds.iter().collect();
    let (c, weights) = fit(&all, novelty)?;
    let calibration = Calibration {
        with_novelty: novelty,
        folds: Some(folds.len()),
        fold_nll: Some(lofo_nll),
        novelty_weights: weights,
        ..c
    };
    let scored = folds
        .iter()
        .flat_map(|f| predictive(f, weights))
        .map(|f| calibration.apply_frame(&f))
        .collect();
    Ok(FoldChoice {
        calibration,
        weights,
        lofo_nll,
        scored,
    })
}
