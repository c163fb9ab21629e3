//! `lieposenet synth`: render a synthetic scene in the 7-Scenes layout.

use anyhow::Result;
use clap::Args;
use lieposenet::data::{self, SynthConfig};
use std::path::PathBuf;

#[derive(Args)]
pub(crate) struct SynthArgs {
    /// Output scene folder.
    #[arg(long)]
    pub(crate) out: PathBuf,
    #[arg(long, default_value_t = 640)]
    pub(crate) width: usize,
    #[arg(long, default_value_t = 480)]
    pub(crate) height: usize,
    #[arg(long, default_value_t = 2)]
    pub(crate) train_seqs: usize,
    /// Default 1 (2 with --built-in).
    #[arg(long)]
    pub(crate) test_seqs: Option<usize>,
    #[arg(long, default_value_t = 300)]
    pub(crate) frames: usize,
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Camera paths of a hand-held scan (the main job's scene) instead of independent wanderings.
    #[arg(long)]
    pub(crate) scan: bool,
    /// The main job's built-in scene itself. With --test-seqs N > 2 its training and test
    /// recordings come out byte-identical, followed by N − 2 more test recordings of the same
    /// scan: a wider test split for runs trained on the built-in scene (`eval --data`). Its seed
    /// is fixed too: another --seed would render another scene.
    #[arg(
        long,
        conflicts_with_all = ["width", "height", "train_seqs", "frames", "scan", "seed"]
    )]
    pub(crate) built_in: bool,
}

pub(crate) fn run(a: SynthArgs) -> Result<()> {
    let cfg = if a.built_in {
        SynthConfig {
            test_sequences: a.test_seqs.unwrap_or(2),
            ..SynthConfig::room_scan()
        }
    } else {
        SynthConfig {
            width: a.width,
            height: a.height,
            train_sequences: a.train_seqs,
            test_sequences: a.test_seqs.unwrap_or(1),
            frames_per_sequence: a.frames,
            seed: a.seed,
            path: if a.scan {
                data::synth::PathKind::Scan
            } else {
                data::synth::PathKind::Wander
            },
            ..SynthConfig::default()
        }
    };
    let s = data::render_scene(&a.out, &cfg)?;
    println!("{}: {s}", a.out.display());
    Ok(())
}
