//! `lieposenet train` (and the command-less main job): one run, several seeds, or one rank of
//! an MPI job.

use super::threads::set_threads;
use anyhow::Result;
use clap::Args;
use lieposenet::baseline::Baseline;
use lieposenet::data::{self, DataFormat, SynthConfig};
use lieposenet::loss::LossKind;
use lieposenet::model::{Activation, Arch, Init};
use lieposenet::run::dist::Comm;
use lieposenet::run::{EpochMetrics, Precision, TrainConfig, Trainer};
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Args, Clone)]
pub(crate) struct TrainArgs {
    /// A scene folder, or a folder of scenes: 7-Scenes, Cambridge Landmarks or COLMAP
    /// (docs/own-scene.md). Default: render and use a small synthetic scene.
    #[arg(long)]
    pub(crate) data: Option<PathBuf>,
    /// Scenes to use (comma separated); default all found under --data.
    #[arg(long, value_delimiter = ',')]
    pub(crate) scenes: Vec<String>,
    /// The layout of --data's scenes (default: recognised from each scene folder's files).
    #[arg(long)]
    pub(crate) format: Option<DataFormat>,
    /// COLMAP scenes without a test.txt: every Nth image by name is a test image.
    #[arg(long, default_value_t = lieposenet::data::layout::DEFAULT_TEST_EVERY)]
    pub(crate) test_every: usize,
    #[arg(long, value_enum, default_value_t = LossKind::LieFull)]
    pub(crate) loss: LossKind,
    #[arg(long, value_enum, default_value_t = Arch::ResNet34)]
    pub(crate) arch: Arch,
    /// Arithmetic of the convolutions: bf16 as PyTorch's CPU autocast (bf16 inputs and
    /// weights, f32 sums; f32 master weights, batch-norm, loss, Adam and checkpoints). Needs
    /// AVX512-BF16. A resumed run keeps its own.
    #[arg(long, value_enum, default_value_t = Precision::Fp32)]
    pub(crate) precision: Precision,
    /// Width of the hidden layer of the head (0: a single 512→K layer).
    #[arg(long, default_value_t = 2048)]
    pub(crate) hidden: usize,
    #[arg(long, value_enum, default_value_t = Activation::Relu)]
    pub(crate) activation: Activation,
    #[arg(long, default_value_t = 0.0)]
    pub(crate) dropout: f32,
    /// Default 10 (paper); 10 on the built-in scene too.
    #[arg(long)]
    pub(crate) epochs: Option<usize>,
    /// Default 64 (paper); 16 on the built-in scene.
    #[arg(long)]
    pub(crate) batch: Option<usize>,
    /// Default 1e-4 (paper), on the built-in scene too.
    #[arg(long)]
    pub(crate) lr: Option<f64>,
    #[arg(long, default_value_t = 5e-4)]
    pub(crate) weight_decay: f64,
    /// Shorter image side after resizing. Default 256 (paper); 64 on the built-in scene.
    #[arg(long)]
    pub(crate) size: Option<usize>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub(crate) threads: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Train once per seed (comma separated), one after another, into OUT/seed-N; `eval` and
    /// `report` on those folders show mean ± std over the seeds.
    #[arg(long, value_delimiter = ',', conflicts_with = "seed")]
    pub(crate) seeds: Vec<u64>,
    /// ImageNet weights for the backbone: torchvision .pth or safetensors.
    #[arg(long)]
    pub(crate) pretrained: Option<PathBuf>,
    /// Read a --pretrained .pth even if its pickle names globals beyond a state dict's
    /// (e.g. os.system); they are never executed, only refused by default.
    #[arg(long)]
    pub(crate) allow_pickle_globals: bool,
    /// Continue from OUT/checkpoint.safetensors if it exists.
    #[arg(long)]
    pub(crate) resume: bool,
    /// StepLR period in epochs (0: constant learning rate).
    #[arg(long, default_value_t = 0)]
    pub(crate) lr_step: usize,
    #[arg(long, default_value_t = 0.5)]
    pub(crate) lr_gamma: f64,
    /// Initial weights (without --pretrained): torchvision's scheme (conv Kaiming fan-out,
    /// PyTorch-default linear layers) or the reference code's (Kaiming fan-in everywhere, zero
    /// biases).
    #[arg(long, value_enum, default_value_t = Init::Torchvision)]
    pub(crate) init: Init,
    /// Colour jitter 0.2 (off in the paper).
    #[arg(long)]
    pub(crate) jitter: bool,
    /// Run folder for checkpoint and metrics. Default runs/<loss>.
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
    /// Hide the progress bar.
    #[arg(long)]
    pub(crate) quiet: bool,
    /// Also checkpoint every N training steps inside an epoch (0: only at epoch ends).
    /// Default: every 10 minutes of training.
    #[arg(long)]
    pub(crate) checkpoint_every: Option<usize>,
    /// Skip a batch whose loss or gradient is NaN/infinite (counted in metrics.json) instead of
    /// stopping the run.
    #[arg(long)]
    pub(crate) skip_nonfinite: bool,
    /// Under mpirun: batch-norm statistics over the whole global batch (every rank's shard),
    /// so N ranks train as one process with the whole batch would.
    #[arg(long)]
    pub(crate) sync_bn: bool,
    /// Under mpirun: seconds a collective may wait for the other ranks before every rank is
    /// stopped with an error.
    #[arg(long, default_value_t = 600.0)]
    pub(crate) comm_timeout: f64,
    /// lie-full: initial learned variance floor `loss.base` (log-variance; the reference's −3 is
    /// σ ≥ 0.22 m / 13°, which Adam barely moves in 10 epochs); see docs/uncertainty.md.
    #[arg(long, default_value_t = lieposenet::loss::FLOOR_INIT, allow_hyphen_values = true)]
    pub(crate) floor_init: f32,
    /// Share of each training sequence kept out of training to fit the covariance calibration
    /// later (`eval --uncertainty --calibrate`), in --holdout-blocks runs of frames.
    #[arg(long, default_value_t = 0.0)]
    pub(crate) holdout: f64,
    /// Runs of consecutive frames the --holdout share of each sequence is split into, each the end
    /// of an equal part of the sequence (1: the sequence's end)
    #[arg(long, default_value_t = lieposenet::data::HOLDOUT_BLOCKS)]
    pub(crate) holdout_blocks: usize,
    /// Learning rate of the loss's own parameters (lie-full's variance floor, posenet-learned's
    /// s_x / s_q); default: --lr, as in the reference.
    #[arg(long)]
    pub(crate) loss_lr: Option<f64>,
    /// lie-full: calibrate Σ on whole held-out recordings. The training recordings are dealt
    /// into K folds; K runs (OUT/folds/fold-I), each trained without one fold, score the fold
    /// they did not see; the scales fitted there are stored in the final run (OUT), trained on
    /// every recording. Costs about K more trainings on (K−1)/K of the data.
    #[arg(long, conflicts_with_all = ["holdout", "seeds"])]
    pub(crate) calibrate_folds: Option<usize>,
}

/// The built-in scene: rendered once into runs/room-scan.
pub(super) fn builtin_scene() -> Result<PathBuf> {
    let dir = PathBuf::from("runs/room-scan");
    let cfg = SynthConfig::room_scan();
    if !dir.join("TrainSplit.txt").exists() {
        eprintln!(
            "rendering the built-in synthetic scene into {} …",
            dir.display()
        );
        data::render_scene_once(&dir, &cfg)?;
    }
    eprintln!("built-in scene ({}): {}", dir.display(), cfg.describe());
    Ok(dir)
}

/// `train`, as one process or as one rank under mpirun; a rank that fails ends every rank.
pub(crate) fn run(a: TrainArgs) -> Result<()> {
    run_with(a, train_seeds_on_pool)
}

/// `body` (the runs of one `train` command) as one process or as one rank under mpirun, on
/// the worker pool with the thread count set; a rank that fails ends every rank.
pub(crate) fn run_with(
    a: TrainArgs,
    body: impl FnOnce(TrainArgs, Arc<dyn Comm>) -> Result<()> + Send + 'static,
) -> Result<()> {
    let comm = lieposenet::run::dist::init(a.comm_timeout)?;
    if comm.size() == 1 {
        return on_pool(a, comm, body);
    }
    let (rank, size) = (comm.rank(), comm.size());
    match on_pool(a, comm.clone(), body) {
        Ok(()) => {
            comm.close();
            Ok(())
        }
        Err(e) => {
            eprintln!("error: rank {rank} of {size}: {e:#}");
            comm.abort(1)
        }
    }
}

/// Sets the thread count and runs `body` on a pool worker.
fn on_pool(
    a: TrainArgs,
    comm: Arc<dyn Comm>,
    body: impl FnOnce(TrainArgs, Arc<dyn Comm>) -> Result<()> + Send + 'static,
) -> Result<()> {
    // Ranks sharing a node share its cores unless told otherwise.
    let local_ranks = std::env::var("OMPI_COMM_WORLD_LOCAL_SIZE")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or(1);
    let threads = a.threads.or_else(|| {
        (local_ranks > 1).then(|| {
            let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
            (cores / local_ranks).max(1)
        })
    });
    set_threads(threads)?;
    // The whole run on a pool worker: its parallel loops start without a wake-up round trip.
    lieposenet::pool::run(move || body(a, comm))
}

/// One run, or (`--seeds`) one run per seed followed by their mean ± std per epoch.
fn train_seeds_on_pool(a: TrainArgs, comm: Arc<dyn Comm>) -> Result<()> {
    if a.seeds.is_empty() {
        return train_one(a, comm, Vec::new());
    }
    let base = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}", a.loss)));
    let mut dirs = Vec::new();
    for &seed in &a.seeds {
        let out = base.join(format!("seed-{seed}"));
        if comm.is_root() {
            println!("== seed {seed} → {}", out.display());
        }
        train_one(
            TrainArgs {
                seed,
                seeds: vec![],
                out: Some(out.clone()),
                ..a.clone()
            },
            comm.clone(),
            Vec::new(),
        )?;
        dirs.push(out);
    }
    if comm.is_root() {
        let groups = lieposenet::report::seeds::load_groups(&dirs)?;
        print!("\n{}", lieposenet::report::seeds::per_epoch_tables(&groups));
    }
    Ok(())
}

/// One run: its header lines, the untrained evaluation (a fresh run only), an epoch line per
/// epoch and the final line; only rank 0 prints.
/// One run, leaving out the training recordings `exclude` (a fold of `--calibrate-folds`).
pub(super) fn train_one(
    a: TrainArgs,
    comm: Arc<dyn Comm>,
    exclude: Vec<lieposenet::data::Recording>,
) -> Result<()> {
    let root = comm.is_root();
    let builtin = a.data.is_none();
    let data = match &a.data {
        Some(d) => d.clone(),
        None if root => {
            let d = builtin_scene()?;
            comm.barrier();
            d
        }
        None => {
            comm.barrier();
            builtin_scene()?
        }
    };
    let cfg = TrainConfig {
        exclude_recordings: exclude,
        ..train_config(&a, data, builtin)?
    };
    let mut t = Trainer::with_comm(cfg, a.resume, comm)?;
    t.options.checkpoint_every = a.checkpoint_every;
    t.options.skip_nonfinite = a.skip_nonfinite;
    if root {
        print_header(&t);
    }
    let bl = t.baseline.clone();
    if root {
        print_baseline(&bl);
    }
    if t.epoch == 0 && t.progress.is_none() {
        let (mt, mr, _) = t.evaluate()?;
        if root {
            println!(
                "epoch  0 (untrained)                          test median {mt:.3} m  {mr:.2}°"
            );
        }
    }
    let started = std::time::Instant::now();
    t.run(!a.quiet, |m| {
        if root {
            print_epoch(m, &bl);
        }
    })?;
    if !root {
        return Ok(());
    }
    if let Some(m) = t.history.last() {
        print_final(m, &bl, started.elapsed().as_secs_f64());
    }
    println!("metrics and checkpoint in {}", t.cfg.out.display());
    Ok(())
}

/// The run's configuration from the arguments; the defaults the built-in scene changes (batch,
/// image size) follow `builtin`.
fn train_config(a: &TrainArgs, data: PathBuf, builtin: bool) -> Result<TrainConfig> {
    Ok(TrainConfig {
        data,
        scenes: a.scenes.clone(),
        format: a.format,
        test_every: a.test_every,
        loss: a.loss,
        arch: a.arch,
        precision: a.precision,
        hidden: a.hidden,
        activation: a.activation,
        dropout: a.dropout,
        epochs: a.epochs.unwrap_or(10),
        batch: a.batch.unwrap_or(if builtin { 16 } else { 64 }),
        lr: a.lr.unwrap_or(1e-4),
        weight_decay: a.weight_decay,
        size: a.size.unwrap_or(if builtin { 64 } else { 256 }),
        seed: a.seed,
        pretrained: a.pretrained.clone(),
        allow_pickle_globals: a.allow_pickle_globals,
        lr_step: a.lr_step,
        lr_gamma: a.lr_gamma,
        jitter: a.jitter,
        init: a.init,
        sync_bn: a.sync_bn,
        stream: false,
        out: a
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("runs/{}", a.loss))),
        floor_init: (a.loss == LossKind::LieFull).then_some(a.floor_init),
        calib_holdout: a.holdout,
        calib_holdout_blocks: a.holdout_blocks,
        exclude_recordings: Vec::new(),
        loss_lr: a.loss_lr,
    })
}

/// The model / data / optimiser line (stderr), with the ranks and the resume position.
fn print_header(t: &Trainer) {
    let ranks = if t.comm.size() > 1 {
        format!(
            " per rank × {} ranks{}",
            t.comm.size(),
            if t.cfg.sync_bn {
                ", sync batch-norm"
            } else {
                ""
            }
        )
    } else {
        String::new()
    };
    eprintln!(
        "{} + {} head ({} init), loss {}, {} train / {} test images at {}px, batch {}, lr {:e}, {} threads{ranks}{}",
        t.cfg.arch,
        t.cfg.hidden,
        if t.cfg.init == lieposenet::model::Init::Reference {
            "reference"
        } else {
            "torchvision"
        },
        t.cfg.loss,
        t.train.len(),
        t.test.len(),
        t.cfg.size,
        t.cfg.batch,
        t.cfg.lr,
        rayon::current_num_threads(),
        if let Some(p) = &t.progress {
            format!(", resuming epoch {} at step {}", t.epoch + 1, p.step + 1)
        } else if t.epoch > 0 {
            format!(", resuming after epoch {}", t.epoch)
        } else {
            String::new()
        }
    );
}

/// The test split's coverage and the constant mean-pose predictor's medians.
fn print_baseline(bl: &Baseline) {
    println!(
        "test split: {:.0} % of test frames lie within {} m and {}° of a training frame",
        100.0 * bl.share_near,
        lieposenet::baseline::NEAR_M,
        lieposenet::baseline::NEAR_DEG
    );
    println!(
        "constant mean-pose predictor (mean training pose for every test frame): \
         test median {:.3} m  {:.2}°",
        bl.median_t_m, bl.median_r_deg
    );
}

/// One epoch's line: loss, throughput, time and test medians.
fn print_epoch(m: &EpochMetrics, bl: &Baseline) {
    println!(
        "epoch {:2}  loss {:9.4}  {:6.1} img/s  {:6.1} s  test median {:.3} m  {:.2}°{}",
        m.epoch,
        m.train_loss,
        m.train_img_per_s,
        m.epoch_seconds,
        m.median_t_m,
        m.median_r_deg,
        bl.flag(m.median_t_m, m.median_r_deg)
    );
}

/// The last epoch's medians against the constant predictor's, and the training time.
fn print_final(m: &EpochMetrics, bl: &Baseline, seconds: f64) {
    println!(
        "final: test median {:.3} m  {:.2}°  vs constant predictor {:.3} m  {:.2}° \
         ({:.0} % and {:.0} % of it), {:.0} s training{}",
        m.median_t_m,
        m.median_r_deg,
        bl.median_t_m,
        bl.median_r_deg,
        100.0 * m.median_t_m / bl.median_t_m,
        100.0 * m.median_r_deg / bl.median_r_deg,
        seconds,
        bl.flag(m.median_t_m, m.median_r_deg)
    );
}
