//! The paper's Table I as Markdown: per-scene median errors of trained runs, seeds grouped,
//! the constant mean-pose predictor beside them.

use super::error::Result;
use super::seeds;
use crate::data::{self, DataFormat, Layout, Loader, LoaderConfig, Split};
use crate::metrics::{median_errors, SceneErrors};
use crate::run::infer::predict_outputs;
use crate::run::restore::{restore, Restored};
use std::path::{Path, PathBuf};

type Column = (String, String, Vec<SceneErrors>, Vec<PathBuf>);

/// What `eval` evaluates runs on; every field left unset is the run's own.
#[derive(Clone, Copy, Debug, Default)]
pub struct EvalData<'a> {
    /// Another data root (`eval --data`).
    pub dir: Option<&'a Path>,
    /// Scenes (`--scenes`); empty: the run's.
    pub scenes: &'a [String],
    /// The layout (`--format`); unset with `dir`: detected.
    pub format: Option<DataFormat>,
    /// COLMAP's every-Nth test split (`--test-every`).
    pub test_every: Option<usize>,
}

/// Table I: per-scene median errors (m, °) on the test split and their average, one column per
/// experiment — runs that differ only in seed are one column showing mean ± std over the seeds
/// — and the constant mean-pose predictor (fitted on each scene's training split) as the last
/// column; an entry no better than the constant in translation or rotation is marked "(≥ const)".
/// After it, the per-epoch tables of [`super::seeds::per_epoch_tables`] when every run has its
/// metrics.json.
pub fn table(runs: &[PathBuf], data: &EvalData) -> Result<String> {
    // (group key, column name, per-run per-scene errors, run folders)
    let mut cols: Vec<Column> = Vec::new();
    let mut constant: Option<SceneErrors> = None;
    for run in runs {
        let (key, name, per) = run_errors(run, data, &mut constant)?;
        match cols.iter_mut().find(|c| c.0 == key) {
            Some(c) => {
                c.2.push(per);
                c.3.push(run.clone());
            }
            None => cols.push((key, name, vec![per], vec![run.clone()])),
        }
    }
    name_seed_columns(&mut cols);
    let constant = constant.unwrap_or_default();
    let mut s = scene_rows(&cols, &constant);
    if runs.iter().all(|r| r.join("metrics.json").is_file()) && data.dir.is_none() {
        s.push('\n');
        s.push_str(&seeds::per_epoch_tables(&seeds::load_groups(runs)?));
    }
    Ok(s)
}

/// One run's per-scene median errors on its test split, with its column's group key (its
/// configuration but seed and folder, and its epochs) and name. The first run also fits
/// `constant`, the constant predictor's errors.
fn run_errors(
    run: &Path,
    data: &EvalData,
    constant: &mut Option<SceneErrors>,
) -> Result<(String, String, SceneErrors)> {
    let mut r = restore(run)?;
    let (dir, sc, layout) = run_data(&r, data);
    let samples = data::load_split_with(&dir, &sc, Split::Test, &layout)?;
    if constant.is_none() {
        let train = data::load_split_with(&dir, &sc, Split::Train, &layout)?;
        *constant = Some(crate::baseline::constant_errors(&train, &samples).2);
    }
    let l = eval_loader(samples, r.cfg.size);
    let outs = predict_outputs(&mut r.net, &l)?;
    let preds: Vec<_> = outs.iter().map(|o| r.loss.predict(o)).collect();
    let (_, _, per) = median_errors(l.samples(), &preds);
    let mut key = serde_json::to_value(&r.cfg)?;
    if let Some(o) = key.as_object_mut() {
        o.remove("seed");
        o.remove("out");
    }
    let key = format!("{key}/{}", r.epoch);
    let name = format!(
        "{} ({}, {} ep)",
        r.cfg.loss,
        run.file_name()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default(),
        r.epoch
    );
    Ok((key, name, per))
}

/// The data a restored run is evaluated on: `data`'s choices, the run's own where unset.
pub(super) fn run_data(r: &Restored, data: &EvalData) -> (PathBuf, Vec<String>, Layout) {
    let dir = data
        .dir
        .map(Path::to_path_buf)
        .unwrap_or(r.cfg.data.clone());
    let sc = if data.scenes.is_empty() {
        r.cfg.scenes.clone()
    } else {
        data.scenes.to_vec()
    };
    let layout = Layout {
        // Another folder's layout is its own; the run's folder is read as it was trained.
        format: data.format.or(if data.dir.is_none() {
            r.cfg.format
        } else {
            None
        }),
        test_every: data.test_every.unwrap_or(r.cfg.test_every),
    };
    (dir, sc, layout)
}

/// The samples in order, in batches of 16, resized to `size` as the run was trained.
pub(super) fn eval_loader(samples: Vec<data::Sample>, size: usize) -> Loader {
    let mut lc = LoaderConfig {
        batch_size: 16,
        shuffle: false,
        ..LoaderConfig::default()
    };
    lc.transform.resize = Some(size);
    Loader::new(samples, lc)
}

/// A column of several seeds is named after their common parent folder.
fn name_seed_columns(cols: &mut [Column]) {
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
}

/// The table itself: the header, a row per scene of any column, and the average row.
fn scene_rows(cols: &[Column], constant: &SceneErrors) -> String {
    let mut all_scenes: Vec<String> = cols
        .iter()
        .flat_map(|(_, _, m, _)| m.iter().flat_map(|x| x.keys().cloned()))
        .collect();
    all_scenes.sort();
    all_scenes.dedup();
    let mut s = String::from("| Scene |");
    for (_, n, _, _) in cols {
        s.push_str(&format!(" {n} |"));
    }
    s.push_str(" constant (mean training pose) |\n|---|");
    s.push_str(&"---|".repeat(cols.len() + 1));
    s.push('\n');
    for sc in &all_scenes {
        s.push_str(&format!("| {sc} |"));
        let base = constant.get(sc).copied();
        for (_, _, m, _) in cols {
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
    let base_avg = (!constant.is_empty()).then(|| scene_average(constant));
    s.push_str("| **Average** |");
    for (_, _, m, _) in cols {
        let (ts, rs): (Vec<f64>, Vec<f64>) = m.iter().map(scene_average).unzip();
        s.push_str(&format!(" **{}** |", cell(&ts, &rs, base_avg)));
    }
    match base_avg {
        Some((t, r)) => s.push_str(&format!(" **{t:.2} m, {r:.2}°** |\n")),
        None => s.push_str(" – |\n"),
    }
    s
}

/// One entry: the runs' mean (± std over several) errors, marked when no better than `base`.
fn cell(ts: &[f64], rs: &[f64], base: Option<(f64, f64)>) -> String {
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
}

/// A run's errors averaged over its scenes (translation, rotation).
fn scene_average(m: &SceneErrors) -> (f64, f64) {
    let n = m.len().max(1) as f64;
    (
        m.values().map(|v| v.0).sum::<f64>() / n,
        m.values().map(|v| v.1).sum::<f64>() / n,
    )
}
