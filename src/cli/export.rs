//! `lieposenet export`: a run's network as a plain torchvision-named state dict.

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

#[derive(Args)]
pub(crate) struct ExportArgs {
    /// A run folder or checkpoint file.
    pub(crate) run: PathBuf,
    /// Output file: `.safetensors`, or `.pth` for `torch.load(f, weights_only=True)`.
    #[arg(long)]
    pub(crate) out: PathBuf,
}

pub(crate) fn run(a: ExportArgs) -> Result<()> {
    let n = lieposenet::run::export(&a.run, &a.out)?;
    println!("wrote {} ({n} tensors, torchvision names)", a.out.display());
    Ok(())
}
