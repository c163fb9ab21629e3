//! `lieposenet report`: the paper's figures, and the per-epoch tables of seed groups.

use anyhow::Result;
use clap::Args;
use lieposenet::report::seeds;
use std::path::PathBuf;

#[derive(Args)]
pub(crate) struct ReportArgs {
    /// Run folders (each holding metrics.json).
    #[arg(required = true)]
    pub(crate) runs: Vec<PathBuf>,
    /// Folder for the PNG files.
    #[arg(long, default_value = "report")]
    pub(crate) out: PathBuf,
    /// Epoch of the bar chart.
    #[arg(long, default_value_t = 10)]
    pub(crate) bar_epoch: usize,
}

pub(crate) fn run(a: ReportArgs) -> Result<()> {
    let files = lieposenet::report::report(&a.runs, &a.out, a.bar_epoch)?;
    files.iter().for_each(|f| println!("wrote {}", f.display()));
    let groups = seeds::load_groups(&a.runs)?;
    print!("\n{}", seeds::per_epoch_tables(&groups));
    Ok(())
}
