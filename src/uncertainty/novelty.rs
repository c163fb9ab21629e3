//! The feature-novelty and neighbour terms of the predictive Σ.

use super::error::{Result, UncertaintyError};
use super::frame::Frame;
use crate::lie::Se3;
use crate::pose::Pose;
use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

/// Neighbours a frame's novelty averages over.
pub(crate) const NOVELTY_K: usize = 10;
/// Bandwidth of the neighbour term's kernel, as a share of the held-out frames' median
/// novelty distance (the ν scale): a bank frame whose features lie this much farther than the
/// nearest one's weighs e^{-1/2} of it.
pub const NOVELTY_KERNEL: f64 = 0.4;
/// Most training frames kept in the bank (evenly spaced when there are more), so a checkpoint
/// grows by at most this × features × 4 bytes (32 MiB at the default 2048 hidden units).
pub const NOVELTY_BANK_MAX: usize = 4096;
/// Key of [`NoveltyMeta`] in a checkpoint's `extra` map.
pub(crate) const NOVELTY_KEY: &str = "uncertainty_novelty";
/// Name of the bank tensor `[frames, features]` in a checkpoint.
pub(crate) const NOVELTY_TENSOR: &str = "novelty.bank";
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
    /// The scale is the median, over the bank's own frames, of their mean distance to the `k`
    /// nearest bank frames of *other* recordings ([`FeatureNovelty::fit_on_bank`], no held-out
    /// frames needed), and Σ̄ is weighted by the fold calibration; false: set on held-out frames.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub between_recordings: bool,
}

/// The network's own measure of how unlike its training frames an image is, added to its Σ.
///
/// Why: the lie-full head learns Σ from the training frames' residuals, and those say little
/// about frames it never saw: its spread varies by 5–10 % between test frames while their
/// errors vary far more, and how far a frame lies from the training frames (which the head
/// cannot see) is what sets most of its error. The features the network's last layer reads do
/// see it: a frame whose features lie far from every training frame's is one the network has
/// to extrapolate to. So the predictive covariance is `Σ = Σ_net + ν²·Σ̄`, with ν the mean
/// Euclidean distance from the frame's features to its `NOVELTY_K` nearest training frames'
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
            return Err(UncertaintyError::Fit(format!(
                "feature novelty needs at least {k} training frames with features (got {})",
                train.len()
            )));
        }
        if held.is_empty() || held.len() != held_sigma.len() {
            return Err(UncertaintyError::Fit(
                "feature novelty needs held-out frames with their covariance".into(),
            ));
        }
        check_frames(train, held, train_poses, dim)?;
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
                between_recordings: false,
            },
        };
        let mut raw: Vec<f64> = held.iter().map(|f| nov.raw_score(f)).collect();
        let med = median(&mut raw);
        if !(med.is_finite() && med > 0.0) {
            return Err(UncertaintyError::Fit(
                "feature novelty: the held-out frames' features coincide with training frames'"
                    .into(),
            ));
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

    /// The term of a network trained on every frame it was given, so with no held-out frames
    /// (`train --calibrate-folds`): the bank is `train` (at most [`NOVELTY_BANK_MAX`], evenly
    /// spaced, with `train_poses` for the neighbour term M unless empty), ν's scale the median
    /// over the bank frames of their mean distance to the `k` nearest bank frames of other
    /// recordings (`recording[i]` is row i's), and Σ̄ the
    /// network's mean Σ over `train_sigma` with `ρ`'s and `φ`'s blocks weighted by `w`
    /// (`D Σ̄ D`, `D = diag(√w_ρ·I₃, √w_φ·I₃)`; the fold calibration fits `w`).
    ///
    /// Why between recordings: a frame of a new recording is as far from the training
    /// recordings as they are from each other, not as far as a training frame is from its
    /// recording's own neighbours. `k` shrinks to the fewest frames of other recordings any
    /// bank frame has (tiny scenes). The same rule applies to each fold model and to the final
    /// model, so ν means the same thing for all of them.
    pub fn fit_on_bank(
        train: &[Vec<f32>],
        recording: &[crate::data::Recording],
        train_poses: &[Pose],
        train_sigma: &[Matrix6<f64>],
        k: usize,
        w: (f64, f64),
    ) -> Result<FeatureNovelty> {
        let dim = train.first().map_or(0, Vec::len);
        if k == 0 || dim == 0 || train.len() != recording.len() || train.len() != train_sigma.len()
        {
            return Err(UncertaintyError::Fit(format!(
                "feature novelty needs training frames with features, recordings and Σ (got {} \
                 frames, {} recordings, {} Σ)",
                train.len(),
                recording.len(),
                train_sigma.len()
            )));
        }
        check_frames(train, &[], train_poses, dim)?;
        let n = train.len().min(NOVELTY_BANK_MAX);
        let rows: Vec<usize> = (0..n).map(|i| i * train.len() / n).collect();
        // Fewer neighbours when a recording has fewer than `k` frames of other recordings in
        // the bank (tiny scenes), so that every frame's scale uses the same count.
        let mut per_rec: std::collections::BTreeMap<&crate::data::Recording, usize> =
            Default::default();
        for &i in &rows {
            *per_rec.entry(&recording[i]).or_default() += 1;
        }
        let k = k.min(n - per_rec.values().max().copied().unwrap_or(n));
        if k == 0 {
            return Err(UncertaintyError::Fit(
                "feature novelty between recordings needs training frames of at least two \
                 recordings"
                    .into(),
            ));
        }
        let mut nov = FeatureNovelty {
            bank: rows
                .iter()
                .flat_map(|&i| train[i].iter().copied())
                .collect(),
            dim,
            poses: match train_poses {
                [] => Vec::new(),
                p => rows.iter().map(|&i| p[i]).collect(),
            },
            meta: NoveltyMeta {
                k,
                scale: 1.0,
                sigma_bar: [[0.0; 6]; 6],
                held_frames: 0,
                kernel: (!train_poses.is_empty()).then_some(NOVELTY_KERNEL),
                between_recordings: true,
            },
        };
        let mut raw = Vec::with_capacity(n);
        for &i in &rows {
            let others: Vec<(f64, usize)> = nov
                .distances(&train[i])
                .into_iter()
                .filter(|&(_, j)| recording[rows[j]] != recording[i])
                .collect();
            let near = nov.nearest(others);
            raw.push(near.iter().map(|v| v.0.sqrt()).sum::<f64>() / near.len() as f64);
        }
        let med = median(&mut raw);
        if !(med.is_finite() && med > 0.0) {
            return Err(UncertaintyError::Fit(
                "feature novelty: the recordings' features coincide".into(),
            ));
        }
        nov.meta.scale = med;
        let bar = train_sigma.iter().sum::<Matrix6<f64>>() / train_sigma.len() as f64;
        let d = |i: usize| if i < 3 { w.0.sqrt() } else { w.1.sqrt() };
        nov.meta.sigma_bar =
            std::array::from_fn(|i| std::array::from_fn(|j| d(i) * bar[(i, j)] * d(j)));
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

    /// Removes a stored bank and its metadata from a checkpoint.
    pub fn remove(ck: &mut crate::io::Checkpoint) {
        ck.novelty
            .retain(|(n, _)| n != NOVELTY_TENSOR && n != NOVELTY_POSES);
        ck.extra.remove(NOVELTY_KEY);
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
            .map_err(|e| UncertaintyError::Stored(format!("invalid `{NOVELTY_KEY}`: {e}")))?;
        let shape = t.shape();
        if shape.len() != 2 || shape[0] == 0 || shape[1] == 0 || meta.k == 0 {
            return Err(UncertaintyError::Stored(format!(
                "`{NOVELTY_TENSOR}` has shape {shape:?}; expected [frames, features]"
            )));
        }
        if !(meta.scale.is_finite() && meta.scale > 0.0) || t.data().iter().any(|v| !v.is_finite())
        {
            return Err(UncertaintyError::Stored(format!(
                "`{NOVELTY_TENSOR}` or its scale is not finite and positive"
            )));
        }
        let poses = match ck.novelty.iter().find(|(n, _)| n == NOVELTY_POSES) {
            None => Vec::new(),
            Some((_, p)) => {
                if p.shape() != [shape[0], 7] {
                    return Err(UncertaintyError::Stored(format!(
                        "`{NOVELTY_POSES}` has shape {:?}; expected [{}, 7] like `{NOVELTY_TENSOR}`",
                        p.shape(),
                        shape[0]
                    )));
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
                    return Err(UncertaintyError::Stored(format!(
                        "`{NOVELTY_POSES}` holds a pose that is not finite or a zero quaternion"
                    )));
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

/// What both fits check: every frame of `train` and `others` has `dim` features, and
/// `train_poses` is empty or holds one pose per training frame.
fn check_frames(
    train: &[Vec<f32>],
    others: &[Vec<f32>],
    train_poses: &[Pose],
    dim: usize,
) -> Result<()> {
    if train.iter().chain(others).any(|f| f.len() != dim) {
        return Err(UncertaintyError::Fit(
            "feature novelty: frames with different feature sizes".into(),
        ));
    }
    if !train_poses.is_empty() && train_poses.len() != train.len() {
        return Err(UncertaintyError::Fit(format!(
            "feature novelty: {} training poses for {} training frames",
            train_poses.len(),
            train.len()
        )));
    }
    Ok(())
}

/// Median of `v` (reordered); NaN when empty.
fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let m = v.len();
    match m {
        0 => f64::NAN,
        _ if m % 2 == 1 => v[m / 2],
        _ => 0.5 * (v[m / 2 - 1] + v[m / 2]),
    }
}
