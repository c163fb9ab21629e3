//! `train --calibrate-folds K`: calibration of lie-full's Σ on whole held-out recordings, so the
//! calibration frames are as new to a network as test frames are, at no cost in accuracy (the
//! final run trains on every recording).

use super::train::{builtin_scene, train_one, TrainArgs};
use anyhow::{bail, Result};
use lieposenet::data::{self, Layout, Recording, Split};
use lieposenet::loss::LossKind;
use lieposenet::run::dist::Comm;
use lieposenet::uncertainty::{FoldChoice, FoldSigma};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// The K fold runs, the final run, then the calibration fitted on the folds' held-out
/// recordings and stored in the final run's checkpoint.
pub(crate) fn train_with_folds(a: TrainArgs, k: usize, comm: Arc<dyn Comm>) -> Result<()> {
    if a.loss != LossKind::LieFull {
        bail!(
            "--calibrate-folds calibrates lie-full's covariance; --loss {} has none",
            a.loss
        );
    }
    let root = comm.is_root();
    // The same data the runs will read (the built-in scene when --data is not given; the runs
    // themselves keep `a.data` as given, so they take the built-in scene's defaults).
    let data = match &a.data {
        Some(d) => d.clone(),
        None => builtin_scene()?,
    };
    let layout = Layout {
        format: a.format,
        test_every: a.test_every,
    };
    let train = data::load_split_with(&data, &a.scenes, Split::Train, &layout)?;
    let folds = data::recording_folds(&train, k)?;
    let base = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}", a.loss)));
    let started = Instant::now();
    let mut runs: Vec<(PathBuf, Vec<Recording>)> = Vec::new();
    for (i, held) in folds.iter().enumerate() {
        let out = base.join("folds").join(format!("fold-{}", i + 1));
        if root {
            println!(
                "== fold {}/{k}: without {} → {}",
                i + 1,
                names(held),
                out.display()
            );
        }
        let args = TrainArgs {
            out: Some(out.clone()),
            calibrate_folds: None,
            ..a.clone()
        };
        train_one(args, comm.clone(), held.clone())?;
        runs.push((out, held.clone()));
    }
    let fold_secs = started.elapsed().as_secs_f64();
    if root {
        println!("== final run on every recording → {}", base.display());
    }
    let final_start = Instant::now();
    let args = TrainArgs {
        out: Some(base.clone()),
        calibrate_folds: None,
        ..a.clone()
    };
    train_one(args, comm.clone(), Vec::new())?;
    let final_secs = final_start.elapsed().as_secs_f64();
    if !root {
        return Ok(());
    }
    let choice = lieposenet::report::uncertainty::calibrate_from_folds(&base, &runs)?;
    print_choice(&choice, &base);
    println!(
        "time: {k} fold runs {:.0} s + final run {:.0} s = {:.1}× the final run alone",
        fold_secs,
        final_secs,
        (fold_secs + final_secs) / final_secs.max(1e-9)
    );
    Ok(())
}

/// `scene seq 1, 4` style list of recordings.
fn names(recs: &[Recording]) -> String {
    let parts: Vec<String> = recs.iter().map(|(s, q)| format!("{s}/{q}")).collect();
    format!("recordings {}", parts.join(", "))
}

/// What the held-out recordings chose, and how the calibrated Σ does on them.
pub(crate) fn print_choice(choice: &FoldChoice, run: &std::path::Path) {
    let c = &choice.calibration;
    let tail = |d: Option<f64>| d.map_or("Gaussian".to_string(), |nu| format!("t{nu}"));
    let rows: Vec<String> = FoldSigma::ALL
        .iter()
        .filter_map(|&sigma| {
            let v: Vec<String> = choice
                .candidates
                .iter()
                .filter(|k| k.sigma == sigma)
                .map(|k| {
                    let how = if k.c_tail { " (C fitted under it)" } else { "" };
                    format!("{}{how} {:.3}", tail(k.dof), k.nll)
                })
                .collect();
            (!v.is_empty()).then(|| format!("{}: {}", sigma.describe(), v.join(", ")))
        })
        .collect();
    println!(
        "held-out recordings chose {}, δ {} (mean NLL per frame on left-out folds: {}){}",
        choice.sigma.describe(),
        tail(c.dof),
        rows.join("; "),
        choice.weights.map_or(String::new(), |(a, b)| format!(
            ", weights ρ × {a:.3}, φ × {b:.3}"
        ))
    );
    println!(
        "calibration on {} frames of held-out recordings: Σ_ρρ × {:.3}, Σ_φφ × {:.3} (stored in {})",
        c.frames,
        c.scale_rho,
        c.scale_phi,
        run.display(),
    );
    println!(
        "{}",
        lieposenet::report::uncertainty::fold_paragraph(choice)
    );
}
