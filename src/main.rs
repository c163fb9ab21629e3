//! The `lieposenet` command line: train, eval, predict, synth, report, bench.

use anyhow::{anyhow, bail, Result};
use clap::{Args, Parser, Subcommand};
use lieposenet::data::{self, SynthConfig};
use lieposenet::model::Activation;
use lieposenet::train::{TrainConfig, Trainer};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "lieposenet",
    version,
    about = "Camera-pose regression (PoseNet / LiePoseNet) on CPUs, in pure Rust.\n\nWith no command, trains on a small built-in synthetic scene."
)]
#[command(args_conflicts_with_subcommands = true)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
    /// With no command: the options of `train`.
    #[command(flatten)]
    train: TrainArgs,
}

// Parsed once per process; the size of the `Train` variant does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
enum Cmd {
    /// Train a PoseNet; without --data, on a built-in synthetic scene.
    Train(Box<TrainArgs>),
    /// Evaluate trained runs on a test split and print the paper's Table I as Markdown.
    Eval(EvalArgs),
    /// Predict poses of images with a trained checkpoint; prints JSON.
    Predict(PredictArgs),
    /// Render a synthetic scene in the 7-Scenes layout.
    Synth(SynthArgs),
    /// Plot median rotation error against epoch (Fig. 4) and the 10-epoch bars (Fig. 3).
    Report(ReportArgs),
    /// Write a run's network as a plain torchvision-named state dict (.safetensors or .pth).
    Export(ExportArgs),
    /// Time training and inference steps of ResNet34 PoseNet on random input.
    Bench(lieposenet::bench::BenchArgs),
}

#[derive(Args, Clone)]
struct TrainArgs {
    /// A 7-Scenes folder (or one scene). Default: render and use a small synthetic scene.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Scenes to use (comma separated); default all found under --data.
    #[arg(long, value_delimiter = ',')]
    scenes: Vec<String>,
    #[arg(long, default_value = "lie-full", value_parser = lieposenet::loss::LOSS_NAMES)]
    loss: String,
    #[arg(long, default_value = "resnet34", value_parser = ["resnet18", "resnet34"])]
    arch: String,
    /// Width of the hidden layer of the head (0: a single 512→K layer).
    #[arg(long, default_value_t = 2048)]
    hidden: usize,
    #[arg(long, default_value = "relu", value_parser = ["relu", "tanh"])]
    activation: String,
    #[arg(long, default_value_t = 0.0)]
    dropout: f32,
    /// Default 10 (paper); 10 on the built-in scene too.
    #[arg(long)]
    epochs: Option<usize>,
    /// Default 64 (paper); 16 on the built-in scene.
    #[arg(long)]
    batch: Option<usize>,
    /// Default 1e-4 (paper), on the built-in scene too.
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long, default_value_t = 5e-4)]
    weight_decay: f64,
    /// Shorter image side after resizing. Default 256 (paper); 64 on the built-in scene.
    #[arg(long)]
    size: Option<usize>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Train once per seed (comma separated), one after another, into OUT/seed-N; `eval` and
    /// `report` on those folders show mean ± std over the seeds.
    #[arg(long, value_delimiter = ',', conflicts_with = "seed")]
    seeds: Vec<u64>,
    /// ImageNet weights for the backbone: torchvision .pth or safetensors.
    #[arg(long)]
    pretrained: Option<PathBuf>,
    /// Read a --pretrained .pth even if its pickle names globals beyond a state dict's
    /// (e.g. os.system); they are never executed, only refused by default.
    #[arg(long)]
    allow_pickle_globals: bool,
    /// Continue from OUT/checkpoint.safetensors if it exists.
    #[arg(long)]
    resume: bool,
    /// StepLR period in epochs (0: constant learning rate).
    #[arg(long, default_value_t = 0)]
    lr_step: usize,
    #[arg(long, default_value_t = 0.5)]
    lr_gamma: f64,
    /// Initial weights (without --pretrained): torchvision's scheme (conv Kaiming fan-out,
    /// PyTorch-default linear layers) or the reference code's (Kaiming fan-in everywhere, zero
    /// biases).
    #[arg(long, default_value = "torchvision", value_parser = lieposenet::model::Init::NAMES)]
    init: String,
    /// Colour jitter 0.2 (off in the paper).
    #[arg(long)]
    jitter: bool,
    /// Run folder for checkpoint and metrics. Default runs/<loss>.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
    /// Also checkpoint every N training steps inside an epoch (0: only at epoch ends).
    /// Default: every 10 minutes of training.
    #[arg(long)]
    checkpoint_every: Option<usize>,
    /// Skip a batch whose loss or gradient is NaN/infinite (counted in metrics.json) instead of
    /// stopping the run.
    #[arg(long)]
    skip_nonfinite: bool,
    /// Under mpirun: batch-norm statistics over the whole global batch (every rank's shard),
    /// so N ranks train as one process with the whole batch would.
    #[arg(long)]
    sync_bn: bool,
    /// Under mpirun: seconds a collective may wait for the other ranks before every rank is
    /// stopped with an error.
    #[arg(long, default_value_t = 600.0)]
    comm_timeout: f64,
    /// lie-full: initial learned variance floor `loss.base` (log-variance; the reference's −3 is
    /// σ ≥ 0.22 m / 13°, which Adam barely moves in 10 epochs); see src/uncertainty.rs.
    #[arg(long, default_value_t = lieposenet::uncertainty::FLOOR_INIT, allow_hyphen_values = true)]
    floor_init: f32,
    /// Share of each training sequence kept out of training to fit the covariance calibration
    /// later (`eval --uncertainty --calibrate`), in --holdout-blocks runs of frames.
    #[arg(long, default_value_t = 0.0)]
    holdout: f64,
    /// Runs of consecutive frames the --holdout share of each sequence is split into, each the end
    /// of an equal part of the sequence (1: the sequence's end)
    #[arg(long, default_value_t = lieposenet::uncertainty::HOLDOUT_BLOCKS)]
    holdout_blocks: usize,
    /// Learning rate of the loss's own parameters (lie-full's variance floor, posenet-learned's
    /// s_x / s_q); default: --lr, as in the reference.
    #[arg(long)]
    loss_lr: Option<f64>,
}

#[derive(Args)]
struct EvalArgs {
    /// Run folders (each holding checkpoint.safetensors).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Data to evaluate on (default: each run's own).
    #[arg(long)]
    data: Option<PathBuf>,
    #[arg(long, value_delimiter = ',')]
    scenes: Vec<String>,
    #[arg(long)]
    threads: Option<usize>,
    /// lie-full runs: calibration (coverage against χ²), Spearman between predicted spread and
    /// error, sparsification curves and AUSE, instead of Table I. For runs trained with
    /// --holdout, Σ is the predictive one: the network's Σ plus novelty terms (how far the
    /// frame's features lie from the training frames', and how widely the poses of the training
    /// frames whose features lie about as close as the nearest one's spread about the
    /// prediction; src/uncertainty.rs). Writes the summary to RUN/uncertainty.json and every
    /// scored frame (errors, δ, ν, d², both Σ) to RUN/uncertainty_frames.csv.
    #[arg(long)]
    uncertainty: bool,
    /// With --uncertainty: first fit the covariance scale on the run's held-out training frames
    /// (`train --holdout`) and store it, with the novelty term's training features, in the
    /// checkpoint; `predict` and `eval` then apply both.
    #[arg(long, requires = "uncertainty")]
    calibrate: bool,
    /// With --calibrate: take δ as a multivariate Student-t with this many degrees of freedom
    /// (its scale matrix the scaled Σ) instead of a Gaussian; `eval` and `predict` then use the
    /// t's regions. The held-out frames come from the training recordings, and new recordings'
    /// errors can have a heavier tail than theirs: on the built-in scene's new recordings, 12
    /// brought the 95.4 % region's coverage from 90–93 % to 94–97 % (README).
    #[arg(long, default_value = "gaussian", value_parser = parse_dof, requires = "calibrate")]
    tail_dof: TailDof,
}

/// `--tail-dof`: degrees of freedom, or None for a Gaussian.
#[derive(Clone, Copy, Debug)]
struct TailDof(Option<f64>);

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

#[derive(Args)]
struct ExportArgs {
    /// A run folder or checkpoint file.
    run: PathBuf,
    /// Output file: `.safetensors`, or `.pth` for `torch.load(f, weights_only=True)`.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct PredictArgs {
    /// A checkpoint file or run folder.
    #[arg(long)]
    checkpoint: PathBuf,
    #[arg(required = true)]
    images: Vec<PathBuf>,
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Args)]
struct SynthArgs {
    /// Output scene folder.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 640)]
    width: usize,
    #[arg(long, default_value_t = 480)]
    height: usize,
    #[arg(long, default_value_t = 2)]
    train_seqs: usize,
    /// Default 1 (2 with --built-in).
    #[arg(long)]
    test_seqs: Option<usize>,
    #[arg(long, default_value_t = 300)]
    frames: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera paths of a hand-held scan (the main job's scene) instead of independent wanderings.
    #[arg(long)]
    scan: bool,
    /// The main job's built-in scene itself. With --test-seqs N > 2 its training and test
    /// recordings come out byte-identical, followed by N − 2 more test recordings of the same
    /// scan: a wider test split for runs trained on the built-in scene (`eval --data`). Its seed
    /// is fixed too: another --seed would render another scene.
    #[arg(
        long,
        conflicts_with_all = ["width", "height", "train_seqs", "frames", "scan", "seed"]
    )]
    built_in: bool,
}

#[derive(Args)]
struct ReportArgs {
    /// Run folders (each holding metrics.json).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Folder for the PNG files.
    #[arg(long, default_value = "report")]
    out: PathBuf,
    /// Epoch of the bar chart.
    #[arg(long, default_value_t = 10)]
    bar_epoch: usize,
}

fn set_threads(n: Option<usize>) -> Result<()> {
    if let Some(n) = n {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .map_err(|e| anyhow!("cannot set up {n} threads: {e}"))?;
    }
    Ok(())
}

/// The built-in scene: rendered once into runs/room-scan.
fn builtin_scene() -> Result<PathBuf> {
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
fn train(a: TrainArgs) -> Result<()> {
    let comm = lieposenet::dist::init(a.comm_timeout)?;
    if comm.size() == 1 {
        return train_seeds(a, comm);
    }
    let (rank, size) = (comm.rank(), comm.size());
    match train_seeds(a, comm.clone()) {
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

/// One run, or (`--seeds`) one run per seed followed by their mean ± std per epoch.
fn train_seeds(a: TrainArgs, comm: std::sync::Arc<dyn lieposenet::dist::Comm>) -> Result<()> {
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
    lieposenet::pool::run(move || train_seeds_on_pool(a, comm))
}

fn train_seeds_on_pool(
    a: TrainArgs,
    comm: std::sync::Arc<dyn lieposenet::dist::Comm>,
) -> Result<()> {
    if a.seeds.is_empty() {
        return train_one(a, comm);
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
        )?;
        dirs.push(out);
    }
    if comm.is_root() {
        let groups = lieposenet::seeds::load_groups(&dirs)?;
        print!("\n{}", lieposenet::seeds::per_epoch_tables(&groups));
    }
    Ok(())
}

fn train_one(a: TrainArgs, comm: std::sync::Arc<dyn lieposenet::dist::Comm>) -> Result<()> {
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
        data,
        scenes: a.scenes.clone(),
        loss: a.loss.clone(),
        arch: a.arch.clone(),
        hidden: a.hidden,
        activation: if a.activation == "tanh" {
            Activation::Tanh
        } else {
            Activation::Relu
        },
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
        init: lieposenet::model::Init::parse(&a.init).map_err(|e| anyhow!(e))?,
        sync_bn: a.sync_bn,
        stream: false,
        out: a
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("runs/{}", a.loss))),
        floor_init: (a.loss == "lie-full").then_some(a.floor_init),
        calib_holdout: a.holdout,
        calib_holdout_blocks: a.holdout_blocks,
        loss_lr: a.loss_lr,
    };
    let mut t = Trainer::with_comm(cfg, a.resume, comm)?;
    t.options.checkpoint_every = a.checkpoint_every;
    t.options.skip_nonfinite = a.skip_nonfinite;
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
    if root {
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
    let bl = t.baseline.clone();
    if root {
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
    })?;
    if !root {
        return Ok(());
    }
    if let Some(m) = t.history.last() {
        println!(
            "final: test median {:.3} m  {:.2}°  vs constant predictor {:.3} m  {:.2}° \
             ({:.0} % and {:.0} % of it), {:.0} s training{}",
            m.median_t_m,
            m.median_r_deg,
            bl.median_t_m,
            bl.median_r_deg,
            100.0 * m.median_t_m / bl.median_t_m,
            100.0 * m.median_r_deg / bl.median_r_deg,
            started.elapsed().as_secs_f64(),
            bl.flag(m.median_t_m, m.median_r_deg)
        );
    }
    println!("metrics and checkpoint in {}", t.cfg.out.display());
    Ok(())
}

fn main() {
    lieposenet::memory::tune_allocator();
    let cli = Cli::parse();
    let r = match cli.cmd {
        None => train(cli.train),
        Some(Cmd::Train(a)) => train(*a),
        Some(Cmd::Eval(a)) => set_threads(a.threads).and_then(|_| {
            let t = lieposenet::pool::run(|| {
                if a.uncertainty {
                    lieposenet::uncertainty::report(
                        &a.runs,
                        a.data.as_deref(),
                        &a.scenes,
                        a.calibrate,
                        a.tail_dof.0,
                    )
                } else {
                    lieposenet::eval::table(&a.runs, a.data.as_deref(), &a.scenes)
                }
            })?;
            print!("{t}");
            Ok(())
        }),
        Some(Cmd::Predict(a)) => set_threads(a.threads).and_then(|_| {
            let j =
                lieposenet::pool::run(|| lieposenet::eval::predict_json(&a.checkpoint, &a.images))?;
            println!("{}", serde_json::to_string_pretty(&j)?);
            Ok(())
        }),
        Some(Cmd::Synth(a)) => {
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
            data::render_scene(&a.out, &cfg)
                .map(|s| println!("{}: {s}", a.out.display()))
                .map_err(anyhow::Error::from)
        }
        Some(Cmd::Report(a)) => {
            lieposenet::report::report(&a.runs, &a.out, a.bar_epoch).and_then(|files| {
                files.iter().for_each(|f| println!("wrote {}", f.display()));
                let groups = lieposenet::seeds::load_groups(&a.runs)?;
                print!("\n{}", lieposenet::seeds::per_epoch_tables(&groups));
                Ok(())
            })
        }
        Some(Cmd::Export(a)) => lieposenet::eval::export(&a.run, &a.out)
            .map(|n| println!("wrote {} ({n} tensors, torchvision names)", a.out.display())),
        Some(Cmd::Bench(a)) => lieposenet::bench::run(&a),
    };
    if let Err(e) = r {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
