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
//! Hence [`crate::loss::FLOOR_INIT`] = −9, below any error the network reaches: the network's variances carry
//! Σ from the first step, and on the built-in scene they rank the test errors in some runs
//! (Spearman ≥ 0.3 in translation and rotation in three of eight seeds, up to 0.60;
//! `docs/uncertainty.md`).
//! `--floor-init -3` gives the reference's start, `--loss-lr` the loss's parameters their own
//! Adam step.
//!
//! ## The novelty term
//! The network's Σ is learnt from the training frames' residuals and varies little between
//! test frames; most of a test frame's error comes from how far it lies from the training
//! frames. [`FeatureNovelty`] measures that in the features the network's last layer reads and
//! adds it to Σ, with the spread of the poses of the training frames whose features are
//! nearest (predictive `Σ = Σ_net + ν²·Σ̄ + M`, its docs say why that form). It needs the
//! held-out frames to put ν on a scale, so runs trained without `--holdout` keep Σ_net alone,
//! except under `train --calibrate-folds`, whose ν is scaled between the training recordings
//! and kept only where the held-out recordings prefer it ([`folds`]).
//!
//! ## The calibration hold-out
//! `train --holdout` keeps frames of every training sequence out of training,
//! [`crate::data::HOLDOUT_BLOCKS`] runs of consecutive frames each ([`crate::data::holdout_split`]); `eval --uncertainty --calibrate` fits the
//! scales there by maximum likelihood. The held-out frames stand in for the test recordings, so
//! they should lie as far from the kept ones as the test frames do.

//!
//! Library code on arrays of frames: nothing here reads a run folder (`report::uncertainty`
//! does). Files: [`distributions`] (χ², F), [`frame`] (one scored frame), [`calibration`]
//! (coverage, the fitted scales), [`folds`] (the Σ of `train --calibrate-folds`), [`novelty`] (the feature-novelty and neighbour terms),
//! [`image`] (the image-novelty Σ),
//! [`ranking`] (Spearman, bootstrap, sparsification), [`summary`] (per-recording rows, the summary).

pub mod calibration;
pub mod distributions;
mod error;
pub mod folds;
pub mod frame;
pub mod image;
pub mod novelty;
pub mod ranking;
pub mod summary;

pub use calibration::*;
pub use distributions::*;
pub use error::UncertaintyError;
pub use folds::{FoldChoice, FoldScores, FoldSigma};
pub use frame::*;
pub use image::{descriptor, ImageNovelty};
pub use novelty::*;
pub use ranking::*;
pub use summary::*;
