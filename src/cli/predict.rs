//! `lieposenet predict`: poses of images, or of every frame of a split, as JSON.

use super::threads::set_threads;
use anyhow::Result;
use clap::{Args, ValueEnum};
use lieposenet::data::{DataFormat, Layout, Split};
use std::path::PathBuf;

#[derive(Args)]
pub(crate) struct PredictArgs {
    /// A checkpoint file or run folder.
    #[arg(long)]
    pub(crate) checkpoint: PathBuf,
    /// Image files (PNG or JPEG).
    #[arg(required_unless_present = "data", conflicts_with = "data")]
    pub(crate) images: Vec<PathBuf>,
    /// Instead of images: every frame of --split of the scenes in this folder (any layout
    /// `train --data` reads), each with its ground-truth pose.
    #[arg(long)]
    pub(crate) data: Option<PathBuf>,
    #[arg(long, value_delimiter = ',', requires = "data")]
    pub(crate) scenes: Vec<String>,
    /// The layout of --data (default: recognised from each scene folder).
    #[arg(long, requires = "data")]
    pub(crate) format: Option<DataFormat>,
    /// COLMAP scenes without a test.txt: every Nth image by name is a test image.
    #[arg(long, default_value_t = lieposenet::data::layout::DEFAULT_TEST_EVERY)]
    pub(crate) test_every: usize,
    #[arg(long, value_enum, default_value = "test", requires = "data")]
    pub(crate) split: SplitArg,
    #[arg(long)]
    pub(crate) threads: Option<usize>,
    /// Arithmetic of the convolutions (bf16 needs AVX512-BF16); checkpoints load in either.
    #[arg(long, value_enum, default_value_t = lieposenet::run::Precision::Fp32)]
    pub(crate) precision: lieposenet::run::Precision,
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum SplitArg {
    Train,
    Test,
}

pub(crate) fn run(a: PredictArgs) -> Result<()> {
    set_threads(a.threads)?;
    lieposenet::run::precision::apply(a.precision)?;
    let j = lieposenet::pool::run(|| match &a.data {
        Some(root) => {
            let split = match a.split {
                SplitArg::Train => Split::Train,
                SplitArg::Test => Split::Test,
            };
            let layout = Layout {
                format: a.format,
                test_every: a.test_every,
            };
            lieposenet::run::predict_split_json(&a.checkpoint, root, &a.scenes, split, &layout)
        }
        None => lieposenet::run::predict_json(&a.checkpoint, &a.images),
    })?;
    println!("{}", serde_json::to_string_pretty(&j)?);
    Ok(())
}
