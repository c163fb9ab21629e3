//! `lieposenet synth`: render a synthetic scene in the 7-Scenes, Cambridge or COLMAP layout.

use anyhow::Result;
use clap::Args;
use lieposenet::data::{self, DataFormat, SynthConfig, SynthOutput};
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
    /// The folder layout to write: 7scenes, cambridge (dataset_train.txt / dataset_test.txt)
    /// or colmap (images/, sparse/0/, train.txt, test.txt).
    #[arg(long, default_value = "7scenes")]
    pub(crate) format: DataFormat,
    /// Write the frames as JPEG of this quality (1–100) instead of PNG.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub(crate) jpeg: Option<u8>,
    /// With --format colmap: the binary model (cameras.bin, images.bin) instead of text.
    #[arg(long)]
    pub(crate) colmap_binary: bool,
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
    if a.colmap_binary && a.format != DataFormat::Colmap {
        anyhow::bail!("--colmap-binary needs --format colmap");
    }
    let how = SynthOutput {
        format: a.format,
        jpeg_quality: a.jpeg,
        colmap_binary: a.colmap_binary,
    };
    let s = data::render_scene_as(&a.out, &cfg, &how)?;
    println!("{} ({} layout): {s}", a.out.display(), a.format.describe());
    Ok(())
}
