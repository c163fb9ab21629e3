//! Evaluation of trained runs (the paper's Table I) and pose prediction for single images.

use crate::data::{self, Loader, LoaderConfig, Split};
use crate::io::Checkpoint;
use crate::loss;
use crate::model::{PoseNet, PoseNetConfig};
use crate::tensor::Tensor;
use crate::train::{median_errors, predict_outputs, SceneErrors, TrainConfig};
use anyhow::{anyhow, Context, Result};
use std::path::{Path, PathBuf};

/// A trained model restored from a checkpoint.
pub struct Restored {
    pub cfg: TrainConfig,
    pub net: PoseNet,
    pub loss: Box<dyn loss::PoseLoss>,
    pub epoch: usize,
    /// lie-full: the covariance calibration stored by `eval --uncertainty --calibrate`.
    pub calibration: Option<crate::uncertainty::Calibration>,
}

/// Loads a checkpoint file, or `RUN/checkpoint.safetensors` when given a run folder.
pub fn restore(path: &Path) -> Result<Restored> {
    let file: PathBuf = if path.is_dir() {
        path.join("checkpoint.safetensors")
    } else {
        path.to_path_buf()
    };
    let c = Checkpoint::load(&file)?;
    let cfg: TrainConfig = serde_json::from_value(c.config.clone())
        .with_context(|| format!("{}: invalid training configuration", file.display()))?;
    let mut loss = loss::build(&cfg.loss).map_err(|e| anyhow!("{}: {e}", file.display()))?;
    for p in loss.params_mut() {
        if let Some((_, t)) = c.loss_params.iter().find(|(n, _)| *n == p.name) {
            if t.len() == p.value.len() {
                p.value.copy_from_slice(t.data());
            }
        }
    }
    let ncfg = PoseNetConfig {
        arch: cfg.arch.clone(),
        hidden: cfg.hidden,
        activation: cfg.activation,
        dropout: cfg.dropout,
        outputs: loss.num_outputs(),
    };
    let mut net = PoseNet::new(&ncfg, 0).map_err(|e| anyhow!("{}: {e}", file.display()))?;
    net.load_all(&c.model)
        .map_err(|e| anyhow!("{}: {e}", file.display()))?;
    let calibration = match c.extra.get(crate::uncertainty::CHECKPOINT_KEY) {
        Some(j) => Some(
            serde_json::from_str(j)
                .with_context(|| format!("{}: invalid covariance calibration", file.display()))?,
        ),
        None => None,
    };
    Ok(Restored {
        cfg,
        net,
        loss,
        epoch: c.epoch,
        calibration,
    })
}

/// Table I: per-scene median errors (m, °) of each run on the test split, and their average.
pub fn table(runs: &[PathBuf], data_dir: Option<&Path>, scenes: &[String]) -> Result<String> {
    let mut cols: Vec<(String, SceneErrors)> = Vec::new();
    for run in runs {
        let mut r = restore(run)?;
        let dir = data_dir
            .map(Path::to_path_buf)
            .unwrap_or(r.cfg.data.clone());
        let sc = if scenes.is_empty() {
            r.cfg.scenes.clone()
        } else {
            scenes.to_vec()
        };
        let samples = data::load_split(&dir, &sc, Split::Test)?;
        let mut lc = LoaderConfig {
            batch_size: 16,
            shuffle: false,
            ..LoaderConfig::default()
        };
        lc.transform.resize = Some(r.cfg.size);
        let l = Loader::new(samples, lc);
        let outs = predict_outputs(&mut r.net, &l)?;
        let preds: Vec<_> = outs.iter().map(|o| r.loss.predict(o)).collect();
        let (_, _, per) = median_errors(l.samples(), &preds);
        let name = format!(
            "{} ({}, {} ep)",
            r.cfg.loss,
            run.file_name()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_default(),
            r.epoch
        );
        cols.push((name, per));
    }
    let mut all_scenes: Vec<String> = cols.iter().flat_map(|(_, m)| m.keys().cloned()).collect();
    all_scenes.sort();
    all_scenes.dedup();
    let mut s = String::from("| Scene |");
    for (n, _) in &cols {
        s.push_str(&format!(" {n} |"));
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(cols.len()));
    s.push('\n');
    for sc in &all_scenes {
        s.push_str(&format!("| {sc} |"));
        for (_, m) in &cols {
            match m.get(sc) {
                Some((t, r)) => s.push_str(&format!(" {t:.2} m, {r:.2}° |")),
                None => s.push_str(" – |"),
            }
        }
        s.push('\n');
    }
    s.push_str("| **Average** |");
    for (_, m) in &cols {
        let n = m.len().max(1) as f64;
        let t: f64 = m.values().map(|v| v.0).sum::<f64>() / n;
        let r: f64 = m.values().map(|v| v.1).sum::<f64>() / n;
        s.push_str(&format!(" **{t:.2} m, {r:.2}°** |"));
    }
    s.push('\n');
    Ok(s)
}

/// Each image's predicted pose (translation, quaternion [w,x,y,z], and for `lie-full` the 6×6
/// covariance in [ρ, φ] order) as JSON.
pub fn predict_json(checkpoint: &Path, images: &[PathBuf]) -> Result<serde_json::Value> {
    let mut r = restore(checkpoint)?;
    let tcfg = crate::data::TransformConfig {
        resize: Some(r.cfg.size),
        ..Default::default()
    };
    let mut out = Vec::new();
    for img in images {
        let rgb = data::transform::decode_image(img)?;
        let rgb = data::transform::resize_shorter(rgb, tcfg.resize);
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let mut chw = vec![0.0f32; 3 * h * w];
        data::transform::normalize_into(&rgb, &mut chw);
        let y = r.net.predict(Tensor::from_vec(&[1, 3, h, w], chw));
        let pose = r.loss.predict(y.data());
        let mut j = serde_json::json!({
            "image": img.display().to_string(),
            "translation": pose.t,
            "quaternion_wxyz": pose.q,
        });
        if let Some(c) = r.loss.covariance(y.data()) {
            crate::uncertainty::describe_covariance(&mut j, &c, r.calibration.as_ref());
        }
        out.push(j);
    }
    Ok(serde_json::Value::Array(out))
}
