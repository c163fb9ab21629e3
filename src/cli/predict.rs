//! `lieposenet predict`: poses of images as JSON.

use super::threads::set_threads;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub(crate) struct PredictArgs {
    /// A checkpoint file or run folder.
    #[arg(long)]
    pub(crate) checkpoint: PathBuf,
    #[arg(required = true)]
    pub(crate) images: Vec<PathBuf>,
    #[arg(long)]
    pub(crate) threads: Option<usize>,
}

pub(crate) fn run(a: PredictArgs) -> Result<()> {
    set_threads(a.threads)?;
    let j = lieposenet::pool::run(|| lieposenet::run::predict_json(&a.checkpoint, &a.images))?;
    println!("{}", serde_json::to_string_pretty(&j)?);
    Ok(())
}
