//! `lieposenet eval`: Table I, or with `--uncertainty` the covariance report.

use super::threads::set_threads;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub(crate) struct EvalArgs {
    /// Run folders (each holding checkpoint.safetensors).
    #[arg(required = true)]
    pub(crate) runs: Vec<PathBuf>,
    /// Data to evaluate on (default: each run's own).
    #[arg(long)]
    pub(crate) data: Option<PathBuf>,
    #[arg(long, value_delimiter = ',')]
    pub(crate) scenes: Vec<String>,
    /// The layout of --data (default: recognised from each scene folder; the run's own data is
    /// read as it was trained).
    #[arg(long)]
    pub(crate) format: Option<lieposenet::data::DataFormat>,
    /// COLMAP scenes without a test.txt: every Nth image by name is a test image (default: the
    /// run's).
    #[arg(long)]
    pub(crate) test_every: Option<usize>,
    #[arg(long)]
    pub(crate) threads: Option<usize>,
    /// Arithmetic of the convolutions (bf16 needs AVX512-BF16); checkpoints load in either.
    #[arg(long, value_enum, default_value_t = lieposenet::run::Precision::Fp32)]
    pub(crate) precision: lieposenet::run::Precision,
    /// lie-full runs: calibration (coverage against χ²), Spearman between predicted spread and
    /// error, sparsification curves and AUSE, instead of Table I. For runs trained with
    /// --holdout, Σ is the predictive one: the network's Σ plus novelty terms (how far the
    /// frame's features lie from the training frames', and how widely the poses of the training
    /// frames whose features lie about as close as the nearest one's spread about the
    /// prediction; src/uncertainty/). Writes the summary to RUN/uncertainty.json and every
    /// scored frame (errors, δ, ν, d², both Σ) to RUN/uncertainty_frames.csv.
    #[arg(long)]
    pub(crate) uncertainty: bool,
    /// With --uncertainty: first fit the covariance scale on the run's held-out training frames
    /// (`train --holdout`) and store it, with the novelty term's training features, in the
    /// checkpoint; `predict` and `eval` then apply both.
    #[arg(long, requires = "uncertainty")]
    pub(crate) calibrate: bool,
    /// With --calibrate: take δ as a multivariate Student-t with this many degrees of freedom
    /// (its scale matrix the scaled Σ) instead of a Gaussian; `eval` and `predict` then use the
    /// t's regions. The held-out frames come from the training recordings, and new recordings'
    /// errors can have a heavier tail than theirs: on the built-in scene's new recordings, 12
    /// brought the 95.4 % region's coverage from 90–93 % to 94–97 % (docs/uncertainty.md).
    #[arg(long, default_value = "gaussian", value_parser = parse_dof, requires = "calibrate")]
    pub(crate) tail_dof: TailDof,
}

/// `--tail-dof`: degrees of freedom, or None for a Gaussian.
#[derive(Clone, Copy, Debug)]
pub(crate) struct TailDof(Option<f64>);

fn parse_dof(s: &str) -> Result<TailDof, String> {
    if s.eq_ignore_ascii_case("gaussian") {
        return Ok(TailDof(None));
    }
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(TailDof(Some(v))),
        _ => Err(format!(
            "expected positive degrees of freedom or `gaussian`, got `{s}`"
        )),
    }
}

pub(crate) fn run(a: EvalArgs) -> Result<()> {
    set_threads(a.threads)?;
    lieposenet::run::precision::apply(a.precision)?;
    let data = lieposenet::report::EvalData {
        dir: a.data.as_deref(),
        scenes: &a.scenes,
        format: a.format,
        test_every: a.test_every,
    };
    let t = lieposenet::pool::run(|| {
        if a.uncertainty {
            lieposenet::report::uncertainty::report(&a.runs, &data, a.calibrate, a.tail_dof.0)
        } else {
            lieposenet::report::table(&a.runs, &data)
        }
    })?;
    print!("{t}");
    Ok(())
}
