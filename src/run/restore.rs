//! A trained model restored from a checkpoint, with what `eval --uncertainty` stored in it.

use super::config::TrainConfig;
use super::error::{Result, RunError};
use crate::io::Checkpoint;
use crate::loss;
use crate::model::PoseNet;
use std::path::{Path, PathBuf};

/// A trained model restored from a checkpoint.
pub struct Restored {
    pub cfg: TrainConfig,
    pub net: PoseNet,
    pub loss: Box<dyn loss::PoseLoss>,
    pub epoch: usize,
    /// lie-full: the covariance calibration stored by `eval --uncertainty --calibrate`.
    pub calibration: Option<crate::uncertainty::Calibration>,
    /// lie-full: the feature-novelty term stored by `eval --uncertainty --calibrate`.
    pub novelty: Option<crate::uncertainty::FeatureNovelty>,
    /// lie-full: the image-novelty Σ stored by `train --calibrate-folds`.
    pub images: Option<crate::uncertainty::ImageNovelty>,
}

/// Loads a checkpoint file, or `RUN/checkpoint.safetensors` when given a run folder.
pub fn restore(path: &Path) -> Result<Restored> {
    let file: PathBuf = if path.is_dir() {
        path.join("checkpoint.safetensors")
    } else {
        path.to_path_buf()
    };
    let c = Checkpoint::load(&file)?;
    let cfg: TrainConfig =
        serde_json::from_value(c.config.clone()).map_err(|source| RunError::StoredJson {
            path: file.clone(),
            what: "invalid training configuration",
            source,
        })?;
    let mut loss = cfg.loss.build();
    for p in loss.params_mut() {
        if let Some((_, t)) = c.loss_params.iter().find(|(n, _)| *n == p.name) {
            if t.len() != p.value.len() {
                return Err(RunError::LossParamSize {
                    at: file.display().to_string(),
                    name: p.name.clone(),
                    got: t.len(),
                    loss: cfg.loss.to_string(),
                    need: p.value.len(),
                });
            }
            p.value.copy_from_slice(t.data());
        }
    }
    let weights = |reason| RunError::Weights {
        path: file.clone(),
        reason,
    };
    let mut net = PoseNet::new(&cfg.network(loss.num_outputs()), 0).map_err(weights)?;
    net.load_all(&c.model).map_err(weights)?;
    let calibration = match c.extra.get(crate::uncertainty::CHECKPOINT_KEY) {
        Some(j) => Some(
            serde_json::from_str(j).map_err(|source| RunError::StoredJson {
                path: file.clone(),
                what: "invalid covariance calibration",
                source,
            })?,
        ),
        None => None,
    };
    let novelty =
        crate::uncertainty::FeatureNovelty::load(&c).map_err(|problem| RunError::Novelty {
            path: file.clone(),
            problem,
        })?;
    let images =
        crate::uncertainty::ImageNovelty::load(&c).map_err(|problem| RunError::Novelty {
            path: file.clone(),
            problem,
        })?;
    if let Some(n) = &novelty {
        let want = if cfg.hidden > 0 { cfg.hidden } else { 512 };
        if n.dim != want {
            return Err(RunError::NoveltyDim {
                path: file,
                dim: n.dim,
                want,
            });
        }
    }
    Ok(Restored {
        cfg,
        net,
        loss,
        epoch: c.epoch,
        calibration,
        novelty,
        images,
    })
}
