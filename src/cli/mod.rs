//! The command line: one file per subcommand; this file declares the commands and dispatches.

mod eval;
mod export;
mod folds;
mod predict;
mod report;
mod synth;
mod threads;
mod train;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "lieposenet",
    version,
    about = "Camera-pose regression (PoseNet / LiePoseNet) on CPUs, in pure Rust.\n\nWith no command, trains on a small built-in synthetic scene."
)]
#[command(args_conflicts_with_subcommands = true)]
pub(crate) struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// With no command: the options of `train`.
    #[command(flatten)]
    train: train::TrainArgs,
}

// Parsed once per process; the size of the `Train` variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Cmd {
    /// Train a PoseNet; without --data, on a built-in synthetic scene.
    Train(Box<train::TrainArgs>),
    /// Evaluate trained runs on a test split and print the paper's Table I as Markdown.
    Eval(eval::EvalArgs),
    /// Predict poses of images with a trained checkpoint; prints JSON.
    Predict(predict::PredictArgs),
    /// Render a synthetic scene in the 7-Scenes, Cambridge or COLMAP layout.
    Synth(synth::SynthArgs),
    /// Plot median rotation error against epoch (Fig. 4) and the 10-epoch bars (Fig. 3).
    Report(report::ReportArgs),
    /// Write a run's network as a plain torchvision-named state dict (.safetensors or .pth).
    Export(export::ExportArgs),
    /// Time training and inference steps of ResNet34 PoseNet on random input.
    Bench(lieposenet::run::bench::BenchArgs),
}

/// `train`, or with `--calibrate-folds` the fold runs, the final run and the calibration.
fn train_or_folds(a: train::TrainArgs) -> Result<()> {
    match a.calibrate_folds {
        Some(k) => train::run_with(a, move |a, comm| folds::train_with_folds(a, k, comm)),
        None => train::run(a),
    }
}

/// Runs the parsed command.
pub(crate) fn dispatch(cli: Cli) -> Result<()> {
    match cli.cmd {
        None => train_or_folds(cli.train),
        Some(Cmd::Train(a)) => train_or_folds(*a),
        Some(Cmd::Eval(a)) => eval::run(a),
        Some(Cmd::Predict(a)) => predict::run(a),
        Some(Cmd::Synth(a)) => synth::run(a),
        Some(Cmd::Report(a)) => report::run(a),
        Some(Cmd::Export(a)) => export::run(a),
        Some(Cmd::Bench(a)) => Ok(lieposenet::run::bench::run(&a)?),
    }
}
