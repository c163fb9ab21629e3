//! `eval --uncertainty` and `--calibrate`: score each lie-full run's test split, write its summary and frames.

use super::error::{ReportError, Result};
use crate::data::{holdout_split, Sample};
use crate::pose::Pose;
use crate::uncertainty::folds::{FoldScores, FoldSigma};
use crate::uncertainty::summary::p90;
use crate::uncertainty::*;
use nalgebra::Matrix6;
use std::collections::BTreeMap;
use std::path::Path;

/// A restored run's frames: prediction, the network's own covariance and error of each sample
/// (evaluation mode), with the features its last layer read.
pub fn frames_of(
    r: &mut crate::run::restore::Restored,
    samples: Vec<Sample>,
) -> Result<(Vec<Frame>, Vec<Vec<f32>>)> {
    let l = super::table::eval_loader(samples, r.cfg.size);
    let (outs, feats) = crate::run::infer::predict_outputs_features(&mut r.net, &l)?;
    let frames = l
        .samples()
        .iter()
        .zip(&outs)
        .map(|(s, o)| {
            let sigma = r
                .loss
                .covariance(o)
                .ok_or_else(|| ReportError::NoCovariance {
                    loss: r.loss.name().to_string(),
                })?;
            Ok(Frame::new(&s.scene, &r.loss.predict(o), &sigma, &s.pose))
        })
        .collect::<Result<Vec<_>>>()?;
    Ok((frames, feats))
}

/// One row of [`FRAMES_FILE`]: which split the frame is from, its scored frame (network's Σ),
/// its feature novelty ν when the run has the term, and the Σ the report scores (predictive,
/// calibrated when a calibration is applied).
pub(crate) struct FrameRow<'a> {
    pub split: &'a str,
    pub net: &'a Frame,
    pub nu: Option<f64>,
    pub scored: &'a Frame,
    /// The frame's recording (`seq-NN`) and number in it.
    pub seq: u32,
    pub frame: u32,
}

/// Writes the rows as CSV: `split,scene,t_err_m,r_err_deg,delta_0..5` (δ = log(μ⁻¹X), `[ρ, φ]`),
/// `nu`, `d2` (6-D Mahalanobis distance under the scored Σ), then the upper triangles of the
/// network's Σ (`net_ij`) and of the scored Σ (`sigma_ij`), row by row, and last the frame's
/// recording and number in it (`seq`, `frame`).
pub(crate) fn write_frames_csv(path: &Path, rows: &[FrameRow]) -> Result<()> {
    let mut out = String::from("split,scene,t_err_m,r_err_deg");
    for i in 0..6 {
        out.push_str(&format!(",delta_{i}"));
    }
    out.push_str(",nu,d2");
    for pre in ["net", "sigma"] {
        for i in 0..6 {
            for j in i..6 {
                out.push_str(&format!(",{pre}_{i}{j}"));
            }
        }
    }
    out.push_str(",seq,frame\n");
    for r in rows {
        out.push_str(&format!(
            "{},{},{:e},{:e}",
            r.split, r.net.scene, r.net.t_err, r.net.r_err
        ));
        for v in r.net.delta.iter() {
            out.push_str(&format!(",{v:e}"));
        }
        match r.nu {
            Some(v) => out.push_str(&format!(",{v:e}")),
            None => out.push(','),
        }
        out.push_str(&format!(",{:e}", r.scored.mahalanobis().0));
        for s in [&r.net.sigma, &r.scored.sigma] {
            for i in 0..6 {
                for j in i..6 {
                    out.push_str(&format!(",{:e}", s[(i, j)]));
                }
            }
        }
        out.push_str(&format!(",{},{}\n", r.seq, r.frame));
    }
    Ok(crate::io::write_atomic(path, |w| {
        w.write_all(out.as_bytes())
    })?)
}

/// `eval --uncertainty`: calibration, ranking and sparsification of each lie-full run on its
/// test split, per scene and overall, as Markdown. With `calibrate`, first fits the per-block
/// scale on the run's held-out training frames and stores it (with the test split's top-decile
/// spreads, for `predict`) in the checkpoint.
pub fn report(
    runs: &[std::path::PathBuf],
    data: &super::table::EvalData,
    calibrate: bool,
    dof: Option<f64>,
) -> Result<String> {
    let mut md = String::new();
    for run in runs {
        md.push_str(&run_section(run, data, calibrate, dof)?);
    }
    Ok(md)
}

/// The network's frames of held-out training frames, with their features.
type HeldFrames = (Vec<Frame>, Vec<Vec<f32>>);

/// One run's test split as the report scores it.
struct TestSplit {
    samples: Vec<Sample>,
    /// The network's own Σ.
    net: Vec<Frame>,
    /// The features its last layer read.
    feats: Vec<Vec<f32>>,
    /// The predictive Σ (the network's, plus the novelty term when the run has it).
    scored: Vec<Frame>,
    /// `scored` with the run's calibration applied, when it has one.
    calibrated: Option<Vec<Frame>>,
}

/// One run's section of [`report`]; a run of another loss gets a line saying it has no Σ. A run
/// folder also gets its [`FRAMES_FILE`] and [`SUMMARY_FILE`].
fn run_section(
    run: &Path,
    data: &super::table::EvalData,
    calibrate: bool,
    dof: Option<f64>,
) -> Result<String> {
    use crate::data::{load_split_with, Split};
    let mut r = crate::run::restore::restore(run)?;
    let mut calibrate = calibrate;
    let mut refit = None;
    if calibrate && r.cfg.calib_holdout == 0.0 {
        if let Some(folds) = fold_runs(run)? {
            // A `train --calibrate-folds` run: fit again from its fold runs.
            refit = Some(fold_paragraph(&calibrate_from_folds(run, &folds)?));
            r = crate::run::restore::restore(run)?;
            calibrate = false;
        }
    }
    let name = format!("{} ({}, {} ep)", r.cfg.loss, run.display(), r.epoch);
    if r.loss.name() != "lie-full" {
        return Ok(format!(
            "### {name}\n\nNo uncertainty to evaluate: `{}` predicts a pose only; `lie-full` is the loss \
             that predicts a covariance.\n\n",
            r.loss.name()
        ));
    }
    let (dir, sc, layout) = super::table::run_data(&r, data);
    let (train, held) = holdout_split(
        load_split_with(&dir, &sc, Split::Train, &layout)?,
        r.cfg.calib_holdout,
        r.cfg.calib_holdout_blocks,
    )?;
    // One read of the test split: `test[i]` is the frame of `test_samples[i]`.
    let test_samples = load_split_with(&dir, &sc, Split::Test, &layout)?;
    let held_ids: Vec<(u32, u32)> = held.iter().map(|s| (s.seq, s.frame)).collect();
    let (test_net, test_feats) = frames_of(&mut r, test_samples.clone())?;
    let (nov, held_frames, mut novelty_note) = novelty_term(&mut r, run, &train, held, calibrate)?;
    // `train --calibrate-folds` may have kept the image-novelty Σ in place of the network's.
    let images = match r.images.take() {
        Some(im) if !calibrate && r.calibration.is_some_and(|c| c.with_image) => Some(im),
        _ => None,
    };
    let test = match (&nov, &images) {
        (n, Some(im)) => {
            let m = n.as_ref().map(|n| (n, &test_feats[..]));
            super::image_novelty::image_frames(&r, im, &test_samples, &test_net, m)?
        }
        (Some(n), None) => with_novelty(&test_net, &test_feats, n),
        (None, None) => test_net.clone(),
    };
    if calibrate {
        let Some(held_frames) = &held_frames else {
            return Err(ReportError::NoHeldOut {
                run: run.to_path_buf(),
            });
        };
        let c = fit_calibration(held_frames, &test_net, &test_feats, nov.as_ref(), dof)?;
        store_calibration(run, &c, nov.as_ref(), None)?;
        r.calibration = Some(c);
    } else if r.calibration.is_some_and(|c| {
        c.with_novelty != (nov.is_some() && images.is_none())
            || c.with_neighbours != nov.as_ref().is_some_and(FeatureNovelty::has_poses)
            || c.with_image != images.is_some()
    }) {
        // A calibration fitted with (without) the novelty term scales a different Σ than
        // the one scored here; it is not used until `--calibrate` fits it again.
        r.calibration = None;
        novelty_note = Some(
            "The stored calibration was fitted on a different Σ (an older `--calibrate`); run \
             `--calibrate` again to fit it on this one.",
        );
    }
    let calibrated: Option<Vec<Frame>> = r.calibration.as_ref().map(|c| match &images {
        Some(_) => test.iter().map(|f| c.apply_frame(f)).collect(),
        None => c.calibrated(&test_net, &test_feats, nov.as_ref()),
    });
    let t = TestSplit {
        samples: test_samples,
        net: test_net,
        feats: test_feats,
        scored: test,
        calibrated,
    };
    let mut md = format!("### {name}\n\n");
    md.push_str(&calibration_paragraph(r.calibration.as_ref()));
    if let Some(p) = refit {
        md.push_str(&format!("{p}\n\n"));
    }
    if let Some(note) = novelty_note {
        md.push_str(&format!("{note}\n\n"));
    }
    match (&nov, &images) {
        (n, Some(im)) => md.push_str(&super::image_novelty::paragraph(im, n.as_ref())),
        (Some(n), None) => md.push_str(&novelty_paragraph(n)),
        (None, None) => {}
    }
    let cal_dof = r.calibration.as_ref().and_then(|c| c.dof);
    let (scenes_md, overall) = summaries(&t, &train, nov.is_some() || images.is_some(), cal_dof);
    md.push_str(&scenes_md);
    if run.is_dir() {
        let held = held_frames.as_ref().map(|h| (&held_ids[..], h));
        write_run_files(
            run,
            &t,
            held,
            nov.as_ref(),
            r.calibration.as_ref(),
            &overall,
        )?;
    }
    Ok(md)
}

/// The novelty term, the held-out frames it was fitted with (when fitted here) and the note
/// to print when the run has no term. The term needs the held-out frames (to put ν on their
/// scale) and the training frames' features, from this run's own split: computed here unless
/// stored.
fn novelty_term(
    r: &mut crate::run::restore::Restored,
    run: &Path,
    train: &[Sample],
    held: Vec<Sample>,
    calibrate: bool,
) -> Result<(
    Option<FeatureNovelty>,
    Option<HeldFrames>,
    Option<&'static str>,
)> {
    if held.is_empty() {
        if let Some(c) = r.calibration.filter(|c| c.with_image) {
            // The image-novelty Σ replaces the network's; `run_section` applies it, with the
            // bank's M when the calibration has it.
            let n = r
                .novelty
                .take()
                .filter(|n| c.with_neighbours && n.has_poses());
            return Ok((n, None, None));
        }
        // `train --calibrate-folds` stores the term it chose with its calibration.
        let folds = r.calibration.and_then(|c| c.folds.map(|_| c.with_novelty));
        if let (Some(true), Some(n)) = (folds, r.novelty.take()) {
            if n.meta.between_recordings && !calibrate {
                return Ok((Some(n), None, None));
            }
        }
        return Ok((
            None,
            None,
            Some(match folds {
                Some(_) => {
                    "No feature-novelty term: on the held-out recordings of `train \
                     --calibrate-folds` the network's Σ alone scored the higher likelihood."
                }
                None => {
                    "No feature-novelty term: the run kept no training frames out (`train \
                     --holdout 0.2` or `--calibrate-folds 3` add one), so Σ is the network's \
                     alone."
                }
            }),
        ));
    }
    if let Some(n) = r.novelty.take().filter(|n| !calibrate && n.has_poses()) {
        // Stored by `--calibrate` from this checkpoint's weights and split: no pass over the
        // training frames needed. (A bank stored without its poses is refitted, so the Σ
        // scored is the current one.)
        return Ok((Some(n), None, None));
    }
    let (held_net, held_feats) = frames_of(r, held)?;
    let (_, train_feats) = frames_of(r, train.to_vec())?;
    let sig: Vec<Matrix6<f64>> = held_net.iter().map(|f| f.sigma).collect();
    let poses: Vec<Pose> = train.iter().map(|s| s.pose).collect();
    let nov = FeatureNovelty::fit(&train_feats, &poses, &held_feats, &sig, NOVELTY_K).map_err(
        |problem| ReportError::Novelty {
            run: run.to_path_buf(),
            problem,
        },
    )?;
    Ok((Some(nov), Some((held_net, held_feats)), None))
}

/// `--calibrate`: the calibration fitted on the held-out frames (of the predictive Σ when the
/// run has the novelty term), with the calibrated test split's top-decile spreads.
fn fit_calibration(
    (held_net, held_feats): &HeldFrames,
    test_net: &[Frame],
    test_feats: &[Vec<f32>],
    nov: Option<&FeatureNovelty>,
    dof: Option<f64>,
) -> Result<Calibration> {
    let mut c = match nov {
        Some(n) => Calibration {
            with_novelty: true,
            with_neighbours: n.has_poses(),
            ..Calibration::fit_with(&with_novelty(held_net, held_feats, n), dof)?
        },
        None => Calibration::fit_with(held_net, dof)?,
    };
    let (mut st, mut sr): (Vec<f64>, Vec<f64>) = c
        .calibrated(test_net, test_feats, nov)
        .iter()
        .map(Frame::spread)
        .unzip();
    c.top_decile = Some((p90(&mut st), p90(&mut sr)));
    Ok(c)
}

/// Stores the calibration and the novelty term or the image-novelty Σ in the run's checkpoint.
fn store_calibration(
    run: &Path,
    c: &Calibration,
    nov: Option<&FeatureNovelty>,
    images: Option<&ImageNovelty>,
) -> Result<()> {
    let file = if run.is_dir() {
        run.join("checkpoint.safetensors")
    } else {
        run.to_path_buf()
    };
    let mut ck = crate::io::Checkpoint::load(&file)?;
    ck.extra
        .insert(CHECKPOINT_KEY.into(), serde_json::to_string(c)?);
    match nov {
        Some(n) => n.store(&mut ck)?,
        // A bank from an earlier calibration would describe a Σ this one does not scale.
        None => FeatureNovelty::remove(&mut ck),
    }
    match images {
        Some(n) => n.store(&mut ck)?,
        None => ImageNovelty::remove(&mut ck),
    }
    ck.save(&file)?;
    Ok(())
}

/// How the Σ `calibrate_from_folds` chose does on the held-out recordings it was fitted on
/// (each scored by the fold model that never saw it): coverage and ranking, one line.
pub fn fold_paragraph(choice: &FoldChoice) -> String {
    let d2: Vec<f64> = choice.scored.iter().map(|f| f.mahalanobis().0).collect();
    let cov = coverage(&d2, 6, &[0.683, 0.954], choice.calibration.dof);
    let (st, sr): (Vec<f64>, Vec<f64>) = choice.scored.iter().map(Frame::spread).unzip();
    let et: Vec<f64> = choice.scored.iter().map(|f| f.t_err).collect();
    let er: Vec<f64> = choice.scored.iter().map(|f| f.r_err).collect();
    format!(
        "On the {} frames of held-out recordings it was fitted on: 6-D coverage {:.1} % / {:.1} % \
         of 68.3 % / 95.4 %, Spearman of the calibrated spread vs error {:.2} (translation) / \
         {:.2} (rotation).{}",
        choice.scored.len(),
        100.0 * cov[0],
        100.0 * cov[1],
        spearman(&st, &et),
        spearman(&sr, &er),
        left_out_sentence(choice),
    )
}

/// Each fold's coverage with the weights and scales fitted on the other folds alone (its
/// recordings met as new ones), and what that spread means for a new set of recordings.
fn left_out_sentence(choice: &FoldChoice) -> String {
    let levels = [0.683, 0.954];
    let covs: Vec<Vec<f64>> = choice
        .left_out_scored
        .iter()
        .filter(|f| !f.is_empty())
        .map(|f| {
            let d2: Vec<f64> = f.iter().map(|x| x.mahalanobis().0).collect();
            coverage(&d2, 6, &levels, choice.calibration.dof)
        })
        .collect();
    if covs.len() < 2 {
        return String::new();
    }
    let each: Vec<String> = covs
        .iter()
        .enumerate()
        .map(|(i, c)| {
            format!(
                "fold {}: {:.1} % / {:.1} %",
                i + 1,
                100.0 * c[0],
                100.0 * c[1]
            )
        })
        .collect();
    let range = |k: usize| {
        let v = covs.iter().map(|c| c[k]);
        (
            v.clone().fold(f64::INFINITY, f64::min),
            v.fold(0.0, f64::max),
        )
    };
    let ((lo68, hi68), (lo95, hi95)) = (range(0), range(1));
    // Within 0.1 of nominal at both levels on every fold: the scales carried between sets of
    // recordings here; otherwise say how far a new set may land.
    let held = covs
        .iter()
        .all(|c| c.iter().zip(levels).all(|(c, p)| (c - p).abs() <= 0.1));
    let verdict = if held {
        "every fold within 0.1 of nominal at both levels".to_string()
    } else {
        format!(
            "so on new recordings expect the 68.3 % region to hold anywhere from about {:.0} % \
             to {:.0} % of frames and the 95.4 % region {:.0} % to {:.0} %: the scale is not \
             the same from one set of recordings to the next",
            100.0 * lo68,
            100.0 * hi68,
            100.0 * lo95,
            100.0 * hi95
        )
    };
    format!(
        " Each fold's recordings scored with the weights and scales fitted on the other folds \
         alone (as a new scene's would be): 6-D coverage {}; {verdict}.",
        each.join(", ")
    )
}

/// A fold run of `train --calibrate-folds`: its folder and the recordings it left out.
pub type FoldRun = (std::path::PathBuf, Vec<crate::data::Recording>);

/// `train --calibrate-folds`: the Σ of `run` (trained on every recording) chosen and
/// calibrated on whole held-out recordings, each scored by the fold model trained without it
/// (`folds`: run folder and the recordings it left out; [`crate::uncertainty::folds`]), and
/// stored in `run`'s checkpoint, with `run`'s own novelty bank when the novelty term is kept.
/// No test frame is read.
pub fn calibrate_from_folds(run: &Path, folds: &[FoldRun]) -> Result<FoldChoice> {
    let mut scores = Vec::new();
    for (fold_run, held) in folds {
        let mut r = crate::run::restore::restore(fold_run)?;
        let (kept, left): (Vec<Sample>, Vec<Sample>) = train_samples(&r)?
            .into_iter()
            .partition(|s| !held.iter().any(|(sc, q)| *sc == s.scene && *q == s.seq));
        let images = super::image_novelty::bank(&r, fold_run, &kept)?;
        let eta = super::image_novelty::etas(&r, &images, &left)?;
        let nov = bank_of(&mut r, fold_run, kept, (1.0, 1.0), true)?;
        let (frames, feats) = frames_of(&mut r, left)?;
        let (nu, m): (Vec<f64>, Vec<Matrix6<f64>>) = frames
            .iter()
            .zip(&feats)
            .map(|(f, x)| {
                let (nu, m) = nov.terms(x, &f.pred);
                (nu, m.expect("the fold bank has its poses"))
            })
            .unzip();
        scores.push(FoldScores {
            nu,
            m,
            eta,
            frames,
            sigma_bar: Matrix6::from_fn(|i, j| nov.meta.sigma_bar[i][j]),
        });
    }
    let mut choice =
        crate::uncertainty::folds::choose(&scores).map_err(|problem| ReportError::Novelty {
            run: run.to_path_buf(),
            problem,
        })?;
    // The image Σ with M needs the bank's poses for M; its Σ̄ is not used there.
    let weights = match choice.sigma {
        FoldSigma::ImageNeighbours => Some((1.0, 1.0)),
        _ => choice.weights,
    };
    let nov = match weights {
        Some(w) => {
            let mut r = crate::run::restore::restore(run)?;
            let train = train_samples(&r)?;
            let poses = matches!(
                choice.sigma,
                FoldSigma::Neighbours | FoldSigma::ImageNeighbours
            );
            Some(bank_of(&mut r, run, train, w, poses)?)
        }
        None => None,
    };
    let images = match choice.image {
        Some((exponents, c)) => {
            let r = crate::run::restore::restore(run)?;
            let train = train_samples(&r)?;
            Some(super::image_novelty::bank(&r, run, &train)?.with_sigma(exponents, &c))
        }
        None => None,
    };
    let (mut st, mut sr): (Vec<f64>, Vec<f64>) = choice.scored.iter().map(Frame::spread).unzip();
    choice.calibration.top_decile = Some((p90(&mut st), p90(&mut sr)));
    store_calibration(run, &choice.calibration, nov.as_ref(), images.as_ref())?;
    Ok(choice)
}

/// The fold runs `RUN/folds/fold-I` of a `train --calibrate-folds` run, in order, each with
/// the recordings it left out; None when `run` has no `folds/`, an error when it has fewer than
/// two fold runs or one that left nothing out.
pub fn fold_runs(run: &Path) -> Result<Option<Vec<FoldRun>>> {
    let dir = run.join("folds");
    if !dir.is_dir() {
        return Ok(None);
    }
    let mut out = Vec::new();
    for i in 1.. {
        let f = dir.join(format!("fold-{i}"));
        if !f.is_dir() {
            break;
        }
        let r = crate::run::restore::restore(&f)?;
        if r.cfg.exclude_recordings.is_empty() {
            return Err(ReportError::FoldRuns {
                dir,
                problem: format!("fold-{i} left no recording out"),
            });
        }
        out.push((f, r.cfg.exclude_recordings));
    }
    if out.len() < 2 {
        return Err(ReportError::FoldRuns {
            dir,
            problem: format!("{} fold run(s) found", out.len()),
        });
    }
    Ok(Some(out))
}

/// Every training frame of the restored run's data (its `exclude_recordings` included).
fn train_samples(r: &crate::run::restore::Restored) -> Result<Vec<Sample>> {
    Ok(crate::data::load_split_with(
        &r.cfg.data,
        &r.cfg.scenes,
        crate::data::Split::Train,
        &r.cfg.layout(),
    )?)
}

/// The between-recordings novelty term of `r` on the frames `bank` it trained on, its Σ̄
/// weighted by `w`, with the bank's poses (the neighbour term) when `poses`
/// ([`FeatureNovelty::fit_on_bank`]).
fn bank_of(
    r: &mut crate::run::restore::Restored,
    run: &Path,
    bank: Vec<Sample>,
    w: (f64, f64),
    poses: bool,
) -> Result<FeatureNovelty> {
    let recs: Vec<crate::data::Recording> = bank.iter().map(|s| (s.scene.clone(), s.seq)).collect();
    let truth: Vec<Pose> = if poses {
        bank.iter().map(|s| s.pose).collect()
    } else {
        Vec::new()
    };
    let (frames, feats) = frames_of(r, bank)?;
    let sig: Vec<Matrix6<f64>> = frames.iter().map(|f| f.sigma).collect();
    FeatureNovelty::fit_on_bank(&feats, &recs, &truth, &sig, NOVELTY_K, w).map_err(|problem| {
        ReportError::Novelty {
            run: run.to_path_buf(),
            problem,
        }
    })
}

/// The paragraph on the stored calibration (or its absence).
fn calibration_paragraph(c: Option<&Calibration>) -> String {
    let source = |c: &Calibration| match c.folds {
        Some(k) => format!(
            "{} frames of whole held-out recordings, each scored by one of {k} fold models \
             trained without it{}",
            c.frames,
            match (c.fold_nll, c.novelty_weights) {
                (Some(nll), w) => {
                    let kept = FoldSigma::of(c);
                    let tried: Vec<String> = FoldSigma::ALL
                        .iter()
                        .zip(nll)
                        .filter_map(|(k, v)| v.map(|v| format!("{} {v:.3}", k.describe())))
                        .collect();
                    format!(
                        "; kept {} by its likelihood on left-out folds (best mean NLL per \
                         frame: {}){}",
                        kept.describe(),
                        tried.join(", "),
                        w.map_or(String::new(), |(a, b)| format!(
                            ", novelty weights ρ × {a:.3}, φ × {b:.3}"
                        ))
                    )
                }
                _ => String::new(),
            }
        ),
        None => format!("{} held-out training frames", c.frames),
    };
    match c {
        Some(c) => format!(
            "Calibration (maximum likelihood on {}, {}, stored in the \
             checkpoint): {}Σ_ρρ × {:.3}, Σ_φφ × {:.3}, cross block × {:.3}.\n\n",
            source(c),
            match c.dof {
                Some(nu) => format!(
                    "δ as a Student-t with {nu} degrees of freedom and this scale matrix, so \
                     the calibrated regions are its own"
                ),
                None => "δ as a Gaussian".to_string(),
            },
            if c.with_novelty { "predictive " } else { "" },
            c.scale_rho,
            c.scale_phi,
            (c.scale_rho * c.scale_phi).sqrt()
        ),
        None => {
            "No calibration stored (`eval --uncertainty --calibrate` fits one).\n\n".to_string()
        }
    }
}

/// The paragraph saying how the predictive Σ is made from the novelty term `n`.
fn novelty_paragraph(n: &FeatureNovelty) -> String {
    if n.meta.between_recordings {
        return format!(
            "Predictive Σ = network's Σ + ν²·Σ̄{}: ν is each frame's mean feature distance to its \
             {} nearest of {} training frames over the median of the same distance between \
             training frames of different recordings ({:.3}), Σ̄ the network's mean Σ over its \
             training frames, each block weighted as fitted on the held-out recordings of \
             `train --calibrate-folds`{} (`FeatureNovelty::fit_on_bank` in \
             `src/uncertainty/novelty.rs`).\n\n",
            if n.has_poses() { " + M" } else { "" },
            n.meta.k,
            n.bank.len() / n.dim,
            n.meta.scale,
            if n.has_poses() {
                ", M the second moment of the look-alike training frames' true poses about the \
                 predicted pose"
            } else {
                ""
            }
        );
    }
    format!(
        "Predictive Σ = network's Σ + ν²·Σ̄{}: ν is each frame's mean feature distance to its {} \
         nearest of {} training frames over the median of {} held-out frames ({:.3}), Σ̄ the \
         network's mean Σ on those{} (`FeatureNovelty` in `src/uncertainty/novelty.rs`).\n\n",
        if n.has_poses() { " + M" } else { "" },
        n.meta.k,
        n.bank.len() / n.dim,
        n.meta.held_frames,
        n.meta.scale,
        match (n.has_poses(), n.meta.kernel) {
            (false, _) => String::new(),
            (true, None) => ", M the second moment of those neighbours' true poses about the \
                             predicted pose"
                .to_string(),
            (true, Some(c)) => format!(
                ", M the second moment of the training frames' true poses about the \
                 predicted pose, each weighted by exp(−½((d − d_min)/h)²) in its feature \
                 distance d (h = {c} × {:.3})",
                n.meta.scale
            ),
        }
    )
}

/// Each scene's summary and per-recording table as Markdown, then the overall summary's when
/// there are several scenes; with the overall summary.
fn summaries(
    t: &TestSplit,
    train: &[Sample],
    has_novelty: bool,
    cal_dof: Option<f64>,
) -> (String, Summary) {
    // The same constant predictor as `eval`'s and the training log's: each scene predicted
    // by its own training frames' mean pose (chordal L2 mean rotation).
    let (const_t, const_r, const_scenes) = crate::baseline::constant_errors(train, &t.samples);
    let novelty = crate::baseline::novelty(train, &t.samples, &const_scenes);
    let mut by_scene: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
    for (i, f) in t.scored.iter().enumerate() {
        by_scene.entry(f.scene.as_str()).or_default().push(i);
    }
    let mut md = String::new();
    for (scene, idx) in &by_scene {
        let owned: Vec<Frame> = idx.iter().map(|&i| t.scored[i].clone()).collect();
        let owned_net: Vec<Frame> = idx.iter().map(|&i| t.net[i].clone()).collect();
        let owned_cal: Option<Vec<Frame>> = t
            .calibrated
            .as_ref()
            .map(|c| idx.iter().map(|&i| c[i].clone()).collect());
        let nov_ref: Vec<f64> = idx.iter().map(|&i| novelty[i]).collect();
        let sum = Summary::of(
            scene,
            &owned,
            owned_cal.as_deref(),
            const_scenes[*scene],
            Some(&nov_ref),
            has_novelty.then_some(&owned_net[..]),
            cal_dof,
        );
        md.push_str(&sum.markdown());
        let scored = owned_cal.as_deref().unwrap_or(&owned);
        let seqs: Vec<u32> = idx.iter().map(|&i| t.samples[i].seq).collect();
        md.push_str(&recordings_markdown(
            &by_recording(scored, &seqs, owned_cal.as_ref().and(cal_dof)),
            owned_cal.is_some(),
        ));
    }
    let overall = Summary::of(
        "all scenes",
        &t.scored,
        t.calibrated.as_deref(),
        (const_t, const_r),
        Some(&novelty),
        has_novelty.then_some(&t.net[..]),
        cal_dof,
    );
    if by_scene.len() > 1 {
        md.push_str(&overall.markdown());
    }
    (md, overall)
}

/// Writes the run folder's [`FRAMES_FILE`] (the test frames, then the held-out frames when
/// this run computed them: `--calibrate`, or no stored term) and [`SUMMARY_FILE`] (`overall`).
fn write_run_files(
    run: &Path,
    t: &TestSplit,
    held: Option<(&[(u32, u32)], &HeldFrames)>,
    nov: Option<&FeatureNovelty>,
    calibration: Option<&Calibration>,
    overall: &Summary,
) -> Result<()> {
    let scored = t.calibrated.as_deref().unwrap_or(&t.scored);
    let nus: Vec<Option<f64>> = t.feats.iter().map(|x| nov.map(|n| n.nu(x))).collect();
    let mut rows: Vec<FrameRow> = (0..t.scored.len())
        .map(|i| FrameRow {
            split: "test",
            net: &t.net[i],
            nu: nus[i],
            scored: &scored[i],
            seq: t.samples[i].seq,
            frame: t.samples[i].frame,
        })
        .collect();
    let held_scored: Option<(Vec<Frame>, Vec<f64>)> = held.zip(nov).map(|((_, (hn, hf)), n)| {
        let fr = match calibration {
            Some(c) => c.calibrated(hn, hf, Some(n)),
            None => with_novelty(hn, hf, n),
        };
        (fr, hf.iter().map(|x| n.nu(x)).collect())
    });
    if let (Some((ids, (hn, _))), Some((hs, hnu))) = (held, &held_scored) {
        rows.extend((0..hn.len()).map(|i| FrameRow {
            split: "held-out",
            net: &hn[i],
            nu: Some(hnu[i]),
            scored: &hs[i],
            seq: ids[i].0,
            frame: ids[i].1,
        }));
    }
    write_frames_csv(&run.join(FRAMES_FILE), &rows)?;
    let json = serde_json::to_string_pretty(overall)?;
    Ok(crate::io::write_atomic(&run.join(SUMMARY_FILE), |w| {
        w.write_all(json.as_bytes())
    })?)
}
