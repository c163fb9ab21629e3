//! Evaluation of trained runs (the paper's Table I) and pose prediction for single images.

use crate::data::{self, Loader, LoaderConfig, Split};
use crate::io::Checkpoint;
use crate::loss;
use crate::model::{PoseNet, PoseNetConfig};
use crate::seeds;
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
    /// lie-full: the feature-novelty term stored by `eval --uncertainty --calibrate`.
    pub novelty: Option<crate::uncertainty::FeatureNovelty>,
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
            if t.len() != p.value.len() {
                return Err(anyhow!(
                    "{}: loss parameter {} has {} values, the loss {} needs {}",
                    file.display(),
                    p.name,
                    t.len(),
                    cfg.loss,
                    p.value.len()
                ));
            }
            p.value.copy_from_slice(t.data());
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
    let novelty = crate::uncertainty::FeatureNovelty::load(&c)
        .map_err(|e| anyhow!("{}: {e}", file.display()))?;
    if let Some(n) = &novelty {
        let want = if cfg.hidden > 0 { cfg.hidden } else { 512 };
        if n.dim != want {
            return Err(anyhow!(
                "{}: the stored novelty bank has {} features per frame, the network's last layer reads {want}",
                file.display(),
                n.dim
            ));
        }
    }
    Ok(Restored {
        cfg,
        net,
        loss,
        epoch: c.epoch,
        calibration,
        novelty,
    })
}

/// One column of Table I: group key, name, per-run per-scene errors, run folders.
type Column = (String, String, Vec<SceneErrors>, Vec<PathBuf>);

/// Table I: per-scene median errors (m, °) on the test split and their average, one column per
/// experiment — runs that differ only in seed are one column showing mean ± std over the seeds
/// — and the constant mean-pose predictor (fitted on each scene's training split) as the last
/// column; an entry no better than the constant in translation or rotation is marked "(≥ const)".
/// After it, the per-epoch tables of [`crate::seeds::per_epoch_tables`] when every run has its
/// metrics.json.
pub fn table(runs: &[PathBuf], data_dir: Option<&Path>, scenes: &[String]) -> Result<String> {
    // (group key, column name, per-run per-scene errors, run folders)
    let mut cols: Vec<Column> = Vec::new();
    let mut constant: Option<SceneErrors> = None;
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
        if constant.is_none() {
            let train = data::load_split(&dir, &sc, Split::Train)?;
            constant = Some(crate::baseline::constant_errors(&train, &samples).2);
        }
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
        let mut key = serde_json::to_value(&r.cfg)?;
        if let Some(o) = key.as_object_mut() {
            o.remove("seed");
            o.remove("out");
        }
        let key = format!("{key}/{}", r.epoch);
        match cols.iter_mut().find(|c| c.0 == key) {
            Some(c) => {
                c.2.push(per);
                c.3.push(run.clone());
            }
            None => {
                let name = format!(
                    "{} ({}, {} ep)",
                    r.cfg.loss,
                    run.file_name()
                        .map(|s| s.to_string_lossy().to_string())
                        .unwrap_or_default(),
                    r.epoch
                );
                cols.push((key, name, vec![per], vec![run.clone()]))
            }
        }
    }
    // A column of several seeds is named after their common parent folder.
    for c in cols.iter_mut() {
        if c.2.len() > 1 {
            let parent = c.3[0].parent().and_then(|p| p.file_name());
            let loss = c.1.split(' ').next().unwrap_or("").to_string();
            let epochs = c.1.rsplit(", ").next().unwrap_or("").trim_end_matches(')');
            c.1 = format!(
                "{loss} ({}, {} seeds, {epochs})",
                parent
                    .map(|p| p.to_string_lossy().to_string())
                    .unwrap_or_default(),
                c.2.len()
            );
        }
    }
    let constant = constant.unwrap_or_default();
    let mut all_scenes: Vec<String> = cols
        .iter()
        .flat_map(|(_, _, m, _)| m.iter().flat_map(|x| x.keys().cloned()))
        .collect();
    all_scenes.sort();
    all_scenes.dedup();
    let mut s = String::from("| Scene |");
    for (_, n, _, _) in &cols {
        s.push_str(&format!(" {n} |"));
    }
    s.push_str(" constant (mean training pose) |\n|---|");
    s.push_str(&"---|".repeat(cols.len() + 1));
    s.push('\n');
    let cell = |ts: &[f64], rs: &[f64], base: Option<(f64, f64)>| -> String {
        let (t, r) = (seeds::stat(ts), seeds::stat(rs));
        let (Some(t), Some(r)) = (t, r) else {
            return "–".into();
        };
        let flag = match base {
            Some((bt, br)) if t.mean >= bt || r.mean >= br => " (≥ const)",
            _ => "",
        };
        if t.n > 1 {
            format!(
                "{:.2} ± {:.2} m, {:.2} ± {:.2}°{flag}",
                t.mean, t.std, r.mean, r.std
            )
        } else {
            format!("{:.2} m, {:.2}°{flag}", t.mean, r.mean)
        }
    };
    for sc in &all_scenes {
        s.push_str(&format!("| {sc} |"));
        let base = constant.get(sc).copied();
        for (_, _, m, _) in &cols {
            let (ts, rs): (Vec<f64>, Vec<f64>) =
                m.iter().filter_map(|x| x.get(sc)).copied().unzip();
            s.push_str(&format!(" {} |", cell(&ts, &rs, base)));
        }
        match base {
            Some((t, r)) => s.push_str(&format!(" {t:.2} m, {r:.2}° |\n")),
            None => s.push_str(" – |\n"),
        }
    }
    // Average over scenes, per run; then mean ± std over the column's runs.
    let avg = |m: &SceneErrors| {
        let n = m.len().max(1) as f64;
        (
            m.values().map(|v| v.0).sum::<f64>() / n,
            m.values().map(|v| v.1).sum::<f64>() / n,
        )
    };
    let base_avg = (!constant.is_empty()).then(|| avg(&constant));
    s.push_str("| **Average** |");
    for (_, _, m, _) in &cols {
        let (ts, rs): (Vec<f64>, Vec<f64>) = m.iter().map(avg).unzip();
        s.push_str(&format!(" **{}** |", cell(&ts, &rs, base_avg)));
    }
    match base_avg {
        Some((t, r)) => s.push_str(&format!(" **{t:.2} m, {r:.2}°** |\n")),
        None => s.push_str(" – |\n"),
    }
    if runs.iter().all(|r| r.join("metrics.json").is_file()) && data_dir.is_none() {
        s.push('\n');
        s.push_str(&seeds::per_epoch_tables(&seeds::load_groups(runs)?));
    }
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
        let (y, feat) = r
            .net
            .predict_with_features(Tensor::from_vec(&[1, 3, h, w], chw));
        let pose = r.loss.predict(y.data());
        let mut j = serde_json::json!({
            "image": img.display().to_string(),
            "translation": pose.t,
            "quaternion_wxyz": pose.q,
        });
        if let Some(c) = r.loss.covariance(y.data()) {
            // With a stored novelty term, Σ is the predictive one `eval --uncertainty` scores.
            // (Only with the calibration fitted on that Σ, or none.)
            let nov = r.novelty.as_ref().filter(|n| {
                r.calibration
                    .is_none_or(|c| c.with_novelty && c.with_neighbours == n.has_poses())
            });
            let c = match nov {
                Some(n) => {
                    let m = nalgebra::Matrix6::from_fn(|i, k| c[i][k]);
                    let terms = n.terms(feat.data(), &pose);
                    j["feature_novelty"] = serde_json::json!(terms.0);
                    // Where the training frames that look like this one were taken, about the
                    // prediction (the neighbour term's 1σ, uncalibrated): large for a frame
                    // that resembles views from elsewhere.
                    if let Some(mm) = &terms.1 {
                        let tr = |o: usize| {
                            (mm[(o, o)] + mm[(o + 1, o + 1)] + mm[(o + 2, o + 2)]).sqrt()
                        };
                        j["neighbour_spread_translation_m"] = serde_json::json!(tr(0));
                        j["neighbour_spread_rotation_deg"] = serde_json::json!(tr(3).to_degrees());
                    }
                    let s = n.add_terms(&m, terms);
                    std::array::from_fn(|i| std::array::from_fn(|k| s[(i, k)]))
                }
                None => c,
            };
            crate::uncertainty::describe_covariance(&mut j, &c, r.calibration.as_ref());
        }
        out.push(j);
    }
    Ok(serde_json::Value::Array(out))
}

/// The file formats `lieposenet export` writes, chosen by the output's extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportFormat {
    /// `.safetensors`: the state dict plus string metadata (loss, arch, hidden, …).
    Safetensors,
    /// `.pth`: what `torch.save(state_dict)` writes; `torch.load(f, weights_only=True)` reads
    /// it as an `OrderedDict` of float32 tensors (see [`crate::io::pth_write`]).
    Pth,
}

impl ExportFormat {
    /// The extensions accepted, as the error message lists them.
    pub const EXTENSIONS: &'static str = ".safetensors or .pth";

    /// The format for `out`'s extension (ASCII case ignored), or an error naming the file.
    pub fn from_path(out: &Path) -> Result<ExportFormat> {
        let ext = out
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("safetensors") => Ok(ExportFormat::Safetensors),
            Some("pth") => Ok(ExportFormat::Pth),
            other => Err(anyhow!(
                "{}: cannot tell the output format from {}; export writes {} files (name the \
                 output model.safetensors or model.pth)",
                out.display(),
                match other {
                    Some(e) => format!("the extension `.{e}`"),
                    None => "a name without an extension".to_string(),
                },
                Self::EXTENSIONS
            )),
        }
    }
}

/// `lieposenet export`: the run's network as a plain torchvision-named state dict
/// (`conv1.weight`, `layer1.0.bn1.running_var`, …, `fc.*`, `pose_head.*`; no `model.` prefix,
/// no loss parameters, no optimiser state, no `num_batches_tracked`), so that
/// `torchvision.models.resnet34()` with `fc = Linear(512, hidden)` and a
/// `pose_head = Linear(hidden, K)` loads it with `load_state_dict`. The format follows `out`'s
/// extension ([`ExportFormat`]): safetensors (`safetensors.torch.load_file`), whose metadata
/// records the loss, output count, hidden width and image size, or `.pth`
/// (`torch.load(out, weights_only=True)`). Returns the number of tensors written.
pub fn export(run: &Path, out: &Path) -> Result<usize> {
    // Refuse an unknown extension before the (slow) restore, and before writing anything.
    let format = ExportFormat::from_path(out)?;
    let r = restore(run)?;
    let sd = r.net.state_dict();
    match format {
        ExportFormat::Safetensors => {
            let mut meta = std::collections::BTreeMap::new();
            meta.insert("loss".to_string(), r.cfg.loss.clone());
            meta.insert("arch".to_string(), r.cfg.arch.clone());
            meta.insert("hidden".to_string(), r.cfg.hidden.to_string());
            meta.insert("outputs".to_string(), r.net.cfg.outputs.to_string());
            meta.insert("image_size".to_string(), r.cfg.size.to_string());
            meta.insert("epochs".to_string(), r.epoch.to_string());
            crate::io::safetensors_io::save_safetensors(out, &sd, &meta)?;
        }
        ExportFormat::Pth => crate::io::save_pth(out, &sd)?,
    }
    Ok(sd.len())
}
