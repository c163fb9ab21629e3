//! Runs that differ only in their seed, taken together: mean ± standard deviation per epoch.
//!
//! A run folder's `metrics.json` holds its configuration, its per-epoch test errors and the
//! constant predictor's errors on the same split (`constant_baseline`). Runs whose
//! configurations are equal once `seed`, `out` and `epochs` are left out form one [`Group`];
//! `lieposenet train --seeds 0,1,2 --out runs/X` writes such a group as `runs/X/seed-0`, ….

use super::error::Result;
use crate::baseline::Baseline;
use crate::run::metrics_file::MetricsFile;
use std::path::{Path, PathBuf};

/// `(epoch, median translation m, median rotation °)`.
pub type EpochErrors = (usize, Option<f64>, Option<f64>);

/// One run's record, read from RUN/metrics.json.
#[derive(Clone, Debug)]
pub struct RunRecord {
    pub dir: PathBuf,
    pub loss: String,
    pub seed: Option<u64>,
    /// The configuration without `seed`, `out` and `epochs`, as JSON text: equal keys, same
    /// experiment.
    pub key: String,
    /// `(epoch, median m, median °)`; `None` for a value written as `null` (non-finite).
    pub epochs: Vec<EpochErrors>,
    pub baseline: Option<Baseline>,
}

/// Reads RUN/metrics.json.
pub fn load(run: &Path) -> Result<RunRecord> {
    let m = MetricsFile::read(run)?;
    let mut cfg = m.config;
    let seed = cfg.get("seed").and_then(|s| s.as_u64());
    if let Some(o) = cfg.as_object_mut() {
        // A longer run of the same experiment logs the same epochs first: the epoch budget is
        // not part of the key either.
        o.remove("seed");
        o.remove("out");
        o.remove("epochs");
    }
    let epochs = m
        .epochs
        .iter()
        .map(|e| {
            let (t, r) = e.medians();
            (e.epoch, t, r)
        })
        .collect();
    Ok(RunRecord {
        dir: run.to_path_buf(),
        loss: m.loss,
        seed,
        key: cfg.to_string(),
        epochs,
        baseline: m.constant_baseline,
    })
}

/// Runs of one experiment, several seeds.
#[derive(Clone, Debug)]
pub struct Group {
    pub name: String,
    pub runs: Vec<RunRecord>,
}

/// Mean ± std of one quantity over a group's seeds at one epoch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stat {
    pub mean: f64,
    /// Sample standard deviation (n − 1); 0 for one run.
    pub std: f64,
    pub n: usize,
}

/// Mean and sample standard deviation; `None` for no values.
pub fn stat(values: &[f64]) -> Option<Stat> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    let std = if n > 1 {
        (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
    } else {
        0.0
    };
    Some(Stat { mean, std, n })
}

impl Group {
    /// Epochs any run logged, ascending.
    pub fn epochs(&self) -> Vec<usize> {
        let mut e: Vec<usize> = self
            .runs
            .iter()
            .flat_map(|r| r.epochs.iter().map(|x| x.0))
            .collect();
        e.sort_unstable();
        e.dedup();
        e
    }

    /// Over the runs that logged a finite value at `epoch`: translation (m) and rotation (°).
    pub fn at(&self, epoch: usize) -> (Option<Stat>, Option<Stat>) {
        let pick = |f: fn(&EpochErrors) -> Option<f64>| -> Vec<f64> {
            self.runs
                .iter()
                .filter_map(|r| r.epochs.iter().find(|x| x.0 == epoch).and_then(f))
                .collect()
        };
        (stat(&pick(|x| x.1)), stat(&pick(|x| x.2)))
    }

    /// The constant predictor of the group's split (the first run that recorded one).
    pub fn baseline(&self) -> Option<&Baseline> {
        self.runs.iter().find_map(|r| r.baseline.as_ref())
    }
}

/// Groups runs with equal configurations (apart from seed and output folder), keeping the
/// order of first appearance. A group of one is named after its folder; a larger group after
/// its runs' common parent folder when they all sit in one (as `--seeds` writes them), else after
/// its loss.
pub fn group(runs: Vec<RunRecord>) -> Vec<Group> {
    let mut groups: Vec<Group> = Vec::new();
    for r in runs {
        match groups.iter_mut().find(|g| g.runs[0].key == r.key) {
            Some(g) => g.runs.push(r),
            None => groups.push(Group {
                name: String::new(),
                runs: vec![r],
            }),
        }
    }
    let folder = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| p.display().to_string())
    };
    for g in groups.iter_mut() {
        g.name = if g.runs.len() == 1 {
            folder(&g.runs[0].dir)
        } else {
            let parent = g.runs[0].dir.parent().map(Path::to_path_buf);
            let same = g
                .runs
                .iter()
                .all(|r| r.dir.parent().map(Path::to_path_buf) == parent);
            match parent.filter(|p| same && !p.as_os_str().is_empty()) {
                Some(p) => folder(&p),
                None => g.runs[0].loss.clone(),
            }
        };
    }
    groups
}

/// Loads and groups run folders.
pub fn load_groups(runs: &[PathBuf]) -> Result<Vec<Group>> {
    Ok(group(
        runs.iter().map(|r| load(r)).collect::<Result<Vec<_>>>()?,
    ))
}

fn fmt_stat(s: Option<Stat>, unit: &str, decimals: usize) -> String {
    match s {
        None => "–".into(),
        Some(s) if s.n > 1 => format!("{:.d$} ± {:.d$}{unit}", s.mean, s.std, d = decimals),
        Some(s) => format!("{:.d$}{unit}", s.mean, d = decimals),
    }
}

/// Markdown tables of the median test errors per epoch, one row per group (mean ± std over its
/// seeds), with the constant predictor as the last column. Values that do not beat the constant
/// predictor are marked with a trailing "(≥ const)".
pub fn per_epoch_tables(groups: &[Group]) -> String {
    let mut epochs: Vec<usize> = groups.iter().flat_map(|g| g.epochs()).collect();
    epochs.sort_unstable();
    epochs.dedup();
    let mut s = String::new();
    for (title, unit, dec, rot) in [
        ("Median rotation error (°)", "°", 2, true),
        ("Median translation error (m)", " m", 3, false),
    ] {
        s.push_str(&format!(
            "{title} on the test split after each epoch (mean ± std over seeds):\n\n| run | seeds |"
        ));
        for e in &epochs {
            s.push_str(&format!(" {e} |"));
        }
        s.push_str(" constant |\n|---|---|");
        s.push_str(&"---|".repeat(epochs.len() + 1));
        s.push('\n');
        for g in groups {
            let base = g
                .baseline()
                .map(|b| if rot { b.median_r_deg } else { b.median_t_m });
            s.push_str(&format!("| {} | {} |", g.name, g.runs.len()));
            for &e in &epochs {
                let (t, r) = g.at(e);
                let v = if rot { r } else { t };
                let flag = match (v, base) {
                    (Some(v), Some(b)) if v.mean >= b => " (≥ const)",
                    _ => "",
                };
                s.push_str(&format!(" {}{flag} |", fmt_stat(v, unit, dec)));
            }
            match base {
                Some(b) => s.push_str(&format!(" {b:.dec$}{unit} |\n")),
                None => s.push_str(" – |\n"),
            }
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(dir: &str, key: &str, r: &[f64]) -> RunRecord {
        RunRecord {
            dir: dir.into(),
            loss: "lie-l1".into(),
            seed: None,
            key: key.into(),
            epochs: r
                .iter()
                .enumerate()
                .map(|(i, &v)| (i + 1, Some(v / 10.0), Some(v)))
                .collect(),
            baseline: Some(Baseline {
                median_t_m: 0.5,
                median_r_deg: 20.0,
                scenes: Default::default(),
                share_near: 1.0,
            }),
        }
    }

    #[test]
    fn groups_by_config_and_averages_seeds() {
        let g = group(vec![
            rec("runs/l1/seed-0", "a", &[30.0, 10.0]),
            rec("runs/other", "b", &[25.0, 21.0]),
            rec("runs/l1/seed-1", "a", &[20.0, 14.0]),
        ]);
        assert_eq!(g.len(), 2);
        assert_eq!((g[0].name.as_str(), g[0].runs.len()), ("l1", 2));
        assert_eq!(g[1].name, "other");
        let (t, r) = g[0].at(2);
        let r = r.unwrap();
        assert_eq!((r.mean, r.n), (12.0, 2));
        assert!((r.std - 8f64.sqrt()).abs() < 1e-12);
        assert!((t.unwrap().mean - 1.2).abs() < 1e-12);
        let table = per_epoch_tables(&g);
        assert!(
            table.contains("| l1 | 2 | 25.00 ± 7.07° (≥ const) | 12.00 ± 2.83° | 20.00° |"),
            "{table}"
        );
        // Means at or above the constant's 20° are flagged.
        assert!(
            table.contains("| other | 1 | 25.00° (≥ const) | 21.00° (≥ const) | 20.00° |"),
            "{table}"
        );
        assert_eq!(stat(&[]), None);
    }
}
