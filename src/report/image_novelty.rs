//! The image-novelty Σ of a run ([`crate::uncertainty::image`]): thumbnails of its frames as
//! training saw them, its bank, and each frame's η.

use super::error::{ReportError, Result};
use crate::data::{Recording, Sample};
use crate::run::restore::Restored;
use crate::uncertainty::{descriptor, FeatureNovelty, Frame, ImageNovelty};
use rayon::prelude::*;
use std::path::Path;

/// Each sample's thumbnail, from its image decoded and resized as the run's loader does.
pub(crate) fn thumbnails(r: &Restored, samples: &[Sample]) -> Result<Vec<Vec<f32>>> {
    let dct = crate::data::TransformConfig::default().dct_scaling;
    let size = Some(r.cfg.size);
    samples
        .par_iter()
        .map(|s| {
            let img = crate::data::transform::load_resized_with(&s.image, size, dct)?;
            Ok(descriptor(&img))
        })
        .collect()
}

/// The bank of the frames `bank` (η's scale set between their recordings).
pub(crate) fn bank(r: &Restored, run: &Path, bank: &[Sample]) -> Result<ImageNovelty> {
    let recs: Vec<Recording> = bank.iter().map(|s| (s.scene.clone(), s.seq)).collect();
    ImageNovelty::fit_on_bank(&thumbnails(r, bank)?, &recs).map_err(|problem| {
        ReportError::Novelty {
            run: run.to_path_buf(),
            problem,
        }
    })
}

/// η of each of `samples` against `nov`'s bank.
pub(crate) fn etas(r: &Restored, nov: &ImageNovelty, samples: &[Sample]) -> Result<Vec<f64>> {
    Ok(thumbnails(r, samples)?.iter().map(|t| nov.eta(t)).collect())
}

/// The frames (the network's, one per sample) with the stored image-novelty Σ in place of the
/// network's, plus the neighbour term M of `neighbours` (the feature bank with its poses and
/// each sample's features) where the calibration has it.
pub(crate) fn image_frames(
    r: &Restored,
    nov: &ImageNovelty,
    samples: &[Sample],
    net: &[Frame],
    neighbours: Option<(&FeatureNovelty, &[Vec<f32>])>,
) -> Result<Vec<Frame>> {
    let eta = etas(r, nov, samples)?;
    Ok(net
        .iter()
        .zip(&eta)
        .enumerate()
        .map(|(i, (f, &e))| {
            let m = neighbours
                .and_then(|(n, feats)| n.neighbour_moment(&feats[i], &f.pred))
                .unwrap_or_else(nalgebra::Matrix6::zeros);
            Frame {
                sigma: nov.sigma(e) + m,
                ..f.clone()
            }
        })
        .collect())
}

/// The paragraph saying how the image-novelty Σ is made (with the neighbour term of
/// `neighbours` where the calibration has it).
pub(crate) fn paragraph(n: &ImageNovelty, neighbours: Option<&FeatureNovelty>) -> String {
    let (gw, gh) = n.meta.grid;
    let (pr, pp) = n.meta.exponents;
    let m = neighbours.map_or(String::new(), |f| {
        format!(
            "; M is the second moment of the training frames' true poses about the predicted \
             pose, each weighted by how close its features lie to the frame's (the {} training \
             frames of `FeatureNovelty::neighbour_moment` in `src/uncertainty/novelty.rs`), its \
             share of Σ fitted with C",
            f.bank.len() / f.dim
        )
    });
    format!(
        "Σ = D(η) C D(η){}, the network's Σ left out: η is the distance from the frame's {gw} × \
         {gh} grey thumbnail to the nearest of {} training thumbnails over the median of the same \
         distance between training frames of different recordings ({:.3}); D(η) = \
         diag(η^{:.2}·I₃, η^{:.2}·I₃); C and the exponents were fitted on the held-out recordings \
         of `train --calibrate-folds` (`src/uncertainty/image.rs`){m}.\n\n",
        if neighbours.is_some() { " + M" } else { "" },
        n.bank.len() / (gw * gh),
        n.meta.scale,
        0.5 * pr,
        0.5 * pp
    )
}
