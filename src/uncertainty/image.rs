//! The image-novelty Σ: how unlike every training image a frame's pixels are, as a scale on a
//! covariance fitted to the errors of whole held-out recordings.
//!
//! Why pixels and not the network's features: on scenes the method was not designed on, the
//! feature distance ν and the network's own Σ ranked the errors of new recordings at −0.03 to
//! 0.39 (`docs/uncertainty.md`), while the distance from a frame's thumbnail to the nearest
//! training thumbnail ranked the held-out recordings' errors as well there as on the built-in
//! scene. A network trained to regress the pose maps look-alike views of different places
//! close together; the thumbnail keeps them apart, and a view from where no training frame was
//! taken has no close thumbnail.
//!
//! The thumbnail ([`descriptor`]) is the frame's grey level averaged over a
//! [`IMAGE_GRID`] grid of cells, standardised to zero mean and unit spread (so that exposure
//! and contrast do not count as novelty). η is the distance to the nearest bank thumbnail over
//! the median of the same distance between bank frames of different recordings. The Σ is
//! `D(η) C D(η)`, `D(η) = diag(η^{p_ρ/2}·I₃, η^{p_φ/2}·I₃)`: the errors' spread grows as a
//! power of η, with C and the powers fitted on held-out recordings ([`super::folds`]).

use super::error::{Result, UncertaintyError};
use crate::data::Recording;
use image::RgbImage;
use nalgebra::Matrix6;
use serde::{Deserialize, Serialize};

/// Thumbnail cells: columns, rows (4:3 like most cameras; other aspects are squeezed).
pub const IMAGE_GRID: (usize, usize) = (8, 6);
/// Smallest η used in Σ: a frame identical to a bank frame (a training frame itself) would
/// otherwise get a zero Σ.
pub const ETA_FLOOR: f64 = 0.05;
/// Key of [`ImageMeta`] in a checkpoint's `extra` map.
pub(crate) const IMAGE_KEY: &str = "uncertainty_image_novelty";
/// Name of the bank of thumbnails `[frames, cells]` in a checkpoint.
pub const IMAGE_TENSOR: &str = "novelty.images";

/// The thumbnail of an image: its luma (ITU-R 601 weights of R, G, B) resampled to
/// [`IMAGE_GRID`] cells by a triangle filter as wide as two cells (each cell a smooth average
/// of the pixels around its centre, so a shift of a few pixels barely moves it), then
/// standardised to zero mean and unit standard deviation over the cells (all zeros for a flat
/// image).
pub fn descriptor(img: &RgbImage) -> Vec<f32> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let (gw, gh) = IMAGE_GRID;
    if w == 0 || h == 0 {
        return vec![0.0; gw * gh];
    }
    let luma: Vec<f64> = img
        .pixels()
        .map(|p| 0.299 * f64::from(p.0[0]) + 0.587 * f64::from(p.0[1]) + 0.114 * f64::from(p.0[2]))
        .collect();
    let (wx, wy) = (triangle_weights(w, gw), triangle_weights(h, gh));
    // Columns first (h × gw), then rows (gh × gw).
    let mut cols = vec![0.0f64; h * gw];
    for y in 0..h {
        for (cx, taps) in wx.iter().enumerate() {
            cols[y * gw + cx] = taps.iter().map(|&(x, t)| t * luma[y * w + x]).sum();
        }
    }
    let v: Vec<f64> = (0..gh * gw)
        .map(|i| {
            let (cy, cx) = (i / gw, i % gw);
            wy[cy].iter().map(|&(y, t)| t * cols[y * gw + cx]).sum()
        })
        .collect();
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n).sqrt();
    if sd < 1e-6 {
        return vec![0.0; v.len()];
    }
    v.iter().map(|x| ((x - mean) / sd) as f32).collect()
}

/// For each of `cells` output cells over `n` input pixels, its `(pixel, weight)` taps: a
/// triangle of half-width one cell (at least one pixel) about the cell's centre, normalised.
fn triangle_weights(n: usize, cells: usize) -> Vec<Vec<(usize, f64)>> {
    let scale = n as f64 / cells as f64;
    let half = scale.max(1.0);
    (0..cells)
        .map(|c| {
            let centre = (c as f64 + 0.5) * scale;
            let lo = (centre - half).floor().max(0.0) as usize;
            let hi = ((centre + half).ceil() as usize).min(n);
            let mut taps: Vec<(usize, f64)> = (lo..hi)
                .map(|x| (x, (1.0 - ((x as f64 + 0.5 - centre) / half).abs()).max(0.0)))
                .filter(|t| t.1 > 0.0)
                .collect();
            if taps.is_empty() {
                // Fewer pixels than cells: the nearest pixel.
                taps.push(((centre as usize).min(n - 1), 1.0));
            }
            let sum: f64 = taps.iter().map(|t| t.1).sum();
            taps.iter_mut().for_each(|t| t.1 /= sum);
            taps
        })
        .collect()
}

/// `D(η) C D(η)` with `D(η) = diag(η^{p_ρ/2}·I₃, η^{p_φ/2}·I₃)`, η floored at [`ETA_FLOOR`].
pub fn image_sigma(eta: f64, (p_rho, p_phi): (f64, f64), c: &Matrix6<f64>) -> Matrix6<f64> {
    let e = eta.max(ETA_FLOOR);
    let d = |i: usize| e.powf(0.5 * if i < 3 { p_rho } else { p_phi });
    Matrix6::from_fn(|i, j| d(i) * c[(i, j)] * d(j))
}

/// What [`ImageNovelty`] keeps beside its bank.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageMeta {
    /// Median, over the bank frames, of the distance to the nearest bank frame of another
    /// recording: η = distance / scale.
    pub scale: f64,
    /// `(columns, rows)` of the thumbnails ([`IMAGE_GRID`] when fitted).
    pub grid: (usize, usize),
    /// `(p_ρ, p_φ)` of [`image_sigma`].
    pub exponents: (f64, f64),
    /// C of [`image_sigma`], `[ρ, φ]`.
    pub shape: [[f64; 6]; 6],
}

/// A bank of training thumbnails and the Σ fitted on them ([`image_sigma`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ImageNovelty {
    /// Row-major `[frames, cells]`.
    pub bank: Vec<f32>,
    pub meta: ImageMeta,
}

impl ImageNovelty {
    /// The bank of `thumbs` (at most [`super::novelty::NOVELTY_BANK_MAX`], evenly spaced) with η's scale
    /// set between its recordings (`recording[i]` is row i's): a frame of a new recording is
    /// as far from the training recordings as they are from each other. Exponents (1, 1) and C
    /// the identity until [`ImageNovelty::with_sigma`].
    pub fn fit_on_bank(thumbs: &[Vec<f32>], recording: &[Recording]) -> Result<ImageNovelty> {
        let cells = IMAGE_GRID.0 * IMAGE_GRID.1;
        if thumbs.len() != recording.len() || thumbs.iter().any(|t| t.len() != cells) {
            return Err(UncertaintyError::Fit(format!(
                "image novelty needs one {cells}-cell thumbnail per training frame (got {} \
                 thumbnails for {} frames)",
                thumbs.len(),
                recording.len()
            )));
        }
        let n = thumbs.len().min(super::novelty::NOVELTY_BANK_MAX);
        let rows: Vec<usize> = (0..n).map(|i| i * thumbs.len() / n).collect();
        let mut nov = ImageNovelty {
            bank: rows
                .iter()
                .flat_map(|&i| thumbs[i].iter().copied())
                .collect(),
            meta: ImageMeta {
                scale: 1.0,
                grid: IMAGE_GRID,
                exponents: (1.0, 1.0),
                shape: std::array::from_fn(|i| std::array::from_fn(|j| f64::from(i == j))),
            },
        };
        let mut raw: Vec<f64> = rows
            .iter()
            .filter_map(|&i| nov.nearest(&thumbs[i], |j| recording[rows[j]] != recording[i]))
            .collect();
        if raw.is_empty() {
            return Err(UncertaintyError::Fit(
                "image novelty between recordings needs training frames of at least two \
                 recordings"
                    .into(),
            ));
        }
        raw.sort_by(f64::total_cmp);
        let med = raw[raw.len() / 2];
        if !(med.is_finite() && med > 0.0) {
            return Err(UncertaintyError::Fit(
                "image novelty: the recordings' thumbnails coincide".into(),
            ));
        }
        nov.meta.scale = med;
        Ok(nov)
    }

    /// The same bank with the Σ's exponents and C.
    pub fn with_sigma(mut self, exponents: (f64, f64), c: &Matrix6<f64>) -> ImageNovelty {
        self.meta.exponents = exponents;
        self.meta.shape = std::array::from_fn(|i| std::array::from_fn(|j| c[(i, j)]));
        self
    }

    /// Distance from `t` to the nearest bank row `j` with `keep(j)`; None when none is kept.
    fn nearest(&self, t: &[f32], keep: impl Fn(usize) -> bool) -> Option<f64> {
        let cells = self.meta.grid.0 * self.meta.grid.1;
        assert_eq!(t.len(), cells, "image novelty: thumbnail size");
        self.bank
            .chunks(cells)
            .enumerate()
            .filter(|(j, _)| keep(*j))
            .map(|(_, b)| {
                b.iter()
                    .zip(t)
                    .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
                    .sum::<f64>()
            })
            .min_by(f64::total_cmp)
            .map(f64::sqrt)
    }

    /// η of a frame with thumbnail `t`.
    pub fn eta(&self, t: &[f32]) -> f64 {
        self.nearest(t, |_| true).unwrap_or(f64::INFINITY) / self.meta.scale
    }

    /// The Σ of a frame at novelty `eta`.
    pub fn sigma(&self, eta: f64) -> Matrix6<f64> {
        let c = Matrix6::from_fn(|i, j| self.meta.shape[i][j]);
        image_sigma(eta, self.meta.exponents, &c)
    }

    /// Stores the bank and its metadata in a checkpoint (replacing earlier ones).
    pub fn store(&self, ck: &mut crate::io::Checkpoint) -> Result<()> {
        let cells = self.meta.grid.0 * self.meta.grid.1;
        ck.novelty.retain(|(n, _)| n != IMAGE_TENSOR);
        ck.novelty.push((
            IMAGE_TENSOR.to_string(),
            crate::Tensor::from_vec(&[self.bank.len() / cells, cells], self.bank.clone()),
        ));
        ck.extra
            .insert(IMAGE_KEY.into(), serde_json::to_string(&self.meta)?);
        Ok(())
    }

    /// Removes a stored bank and its metadata from a checkpoint.
    pub fn remove(ck: &mut crate::io::Checkpoint) {
        ck.novelty.retain(|(n, _)| n != IMAGE_TENSOR);
        ck.extra.remove(IMAGE_KEY);
    }

    /// The stored one, if the checkpoint has both parts; an error if they disagree or are not
    /// finite, or C is not positive definite.
    pub fn load(ck: &crate::io::Checkpoint) -> Result<Option<ImageNovelty>> {
        let (Some(meta), Some((_, t))) = (
            ck.extra.get(IMAGE_KEY),
            ck.novelty.iter().find(|(n, _)| n == IMAGE_TENSOR),
        ) else {
            return Ok(None);
        };
        let meta: ImageMeta = serde_json::from_str(meta)
            .map_err(|e| UncertaintyError::Stored(format!("invalid `{IMAGE_KEY}`: {e}")))?;
        let cells = meta.grid.0 * meta.grid.1;
        if meta.grid != IMAGE_GRID || t.shape().len() != 2 || t.shape()[1] != cells {
            return Err(UncertaintyError::Stored(format!(
                "`{IMAGE_TENSOR}` has shape {:?} for a {:?} grid; this build makes {:?} \
                 thumbnails",
                t.shape(),
                meta.grid,
                IMAGE_GRID
            )));
        }
        let (pr, pp) = meta.exponents;
        let c = Matrix6::from_fn(|i, j| meta.shape[i][j]);
        let finite = meta.scale.is_finite()
            && meta.scale > 0.0
            && pr.is_finite()
            && pp.is_finite()
            && t.data().iter().all(|v| v.is_finite());
        if !finite || t.shape()[0] == 0 || c.cholesky().is_none() {
            return Err(UncertaintyError::Stored(format!(
                "`{IMAGE_TENSOR}` is empty, or it or `{IMAGE_KEY}` holds a value that is not \
                 finite, or its C is not positive definite"
            )));
        }
        Ok(Some(ImageNovelty {
            bank: t.data().to_vec(),
            meta,
        }))
    }
}
