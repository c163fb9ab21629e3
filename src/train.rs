//! The training loop: data → PoseNet on a tape → closed-form pose loss → backward → Adam,
//! with per-epoch evaluation on the test split, metrics files and atomic checkpoints.

use crate::autodiff::Tape;
use crate::baseline::Baseline;
use crate::data::{self, Loader, LoaderConfig, Sample, Split};
use crate::dist::{self, Comm, GradSync};
use crate::guard::{self, check_finite, EpochProgress, NonFinite};
use crate::io::Checkpoint;
use crate::lock::RunLock;
use crate::loss::{self, PoseLoss};
use crate::metrics;
use crate::model::{init, Activation, Init, PoseNet, PoseNetConfig};
use crate::ops::Mode;
use crate::optim::{Adam, Moments, StepLr};
use crate::tensor::Tensor;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Everything a run depends on; stored in each checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub data: PathBuf,
    pub scenes: Vec<String>,
    pub loss: String,
    pub arch: String,
    pub hidden: usize,
    pub activation: Activation,
    pub dropout: f32,
    pub epochs: usize,
    pub batch: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Shorter image side after resizing.
    pub size: usize,
    pub seed: u64,
    pub pretrained: Option<PathBuf>,
    /// Read a `--pretrained` `.pth` even if its pickle names globals a state dict does not need.
    #[serde(default)]
    pub allow_pickle_globals: bool,
    /// StepLR: halve (`lr_gamma`) every `lr_step` epochs; 0 = constant.
    pub lr_step: usize,
    pub lr_gamma: f64,
    pub jitter: bool,
    pub out: PathBuf,
    /// Initial weights when not loading `pretrained`: torchvision's scheme or the reference
    /// code's (see [`crate::model::init`]).
    #[serde(default)]
    pub init: Init,
    /// Data-parallel runs: batch-norm statistics over the whole global batch (every rank's
    /// shard) instead of each rank's own.
    #[serde(default)]
    pub sync_bn: bool,
    /// Decode every batch from disk, as for a dataset too large to cache (the epoch benchmark
    /// times this, like PyTorch's DataLoader); otherwise datasets under 2 GB of pixels are decoded
    /// once and kept.
    #[serde(default)]
    pub stream: bool,
    /// lie-full: initial value of the learned variance floor `loss.base` (None: the loss's own
    /// default, the reference's −3). See `uncertainty.rs` for why the CLI starts it lower.
    #[serde(default)]
    pub floor_init: Option<f32>,
    /// Share of each training sequence kept out of training (see `calib_holdout_blocks`), for
    /// fitting the covariance calibration (`eval --uncertainty --calibrate`); 0 trains on
    /// everything.
    #[serde(default)]
    pub calib_holdout: f64,
    /// Held-out runs per sequence (see [`crate::uncertainty::holdout_split`]); runs saved before
    /// it was recorded held out one, their sequences' ends.
    #[serde(default = "legacy_holdout_blocks")]
    pub calib_holdout_blocks: usize,
    /// Learning rate of the loss's own parameters (lie-full's variance floor, PoseNet-learned's
    /// s_x / s_q); None: the network's (the reference's single group). Adam moves a parameter
    /// by about its lr per step whatever its gradient, so at the network's 1e-4 a floor started
    /// at −3 cannot reach the error scale in a few hundred steps.
    #[serde(default)]
    pub loss_lr: Option<f64>,
}

fn legacy_holdout_blocks() -> usize {
    crate::uncertainty::HOLDOUT_BLOCKS_LEGACY
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            data: PathBuf::new(),
            scenes: vec![],
            loss: "lie-full".into(),
            arch: "resnet34".into(),
            hidden: 2048,
            activation: Activation::Relu,
            dropout: 0.0,
            epochs: 10,
            batch: 64,
            lr: 1e-4,
            weight_decay: 5e-4,
            size: 256,
            seed: 0,
            pretrained: None,
            allow_pickle_globals: false,
            lr_step: 0,
            lr_gamma: 0.5,
            jitter: false,
            out: PathBuf::from("runs/run"),
            init: Init::Torchvision,
            sync_bn: false,
            stream: false,
            floor_init: None,
            calib_holdout: 0.0,
            calib_holdout_blocks: crate::uncertainty::HOLDOUT_BLOCKS,
            loss_lr: None,
        }
    }
}

/// Per scene: (median translation error in m, median rotation error in °).
pub type SceneErrors = BTreeMap<String, (f64, f64)>;

/// Test-split errors after one epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub train_loss: f64,
    pub median_t_m: f64,
    pub median_r_deg: f64,
    /// Per scene: (median translation m, median rotation °).
    pub scenes: BTreeMap<String, (f64, f64)>,
    pub epoch_seconds: f64,
    pub train_img_per_s: f64,
    /// Batches skipped for a non-finite loss or gradient (`--skip-nonfinite`).
    #[serde(default)]
    pub skipped_batches: usize,
}

/// How a run behaves under faults; not part of the run's identity (not in the checkpoint).
#[derive(Clone, Debug, PartialEq)]
pub struct RunOptions {
    /// A mid-epoch checkpoint every N training steps (`Some(0)`: only at epoch ends); `None`:
    /// one after each `checkpoint_minutes` of training.
    pub checkpoint_every: Option<usize>,
    pub checkpoint_minutes: f64,
    /// Skip (and count) a batch whose loss or gradient is not finite, instead of stopping.
    pub skip_nonfinite: bool,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            checkpoint_every: None,
            checkpoint_minutes: 10.0,
            skip_nonfinite: false,
        }
    }
}

/// Median errors of `predictions` against the samples' poses, overall and per scene.
pub fn median_errors(samples: &[Sample], predictions: &[crate::Pose]) -> (f64, f64, SceneErrors) {
    let mut by_scene: BTreeMap<String, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    let (mut ts, mut rs) = (Vec::new(), Vec::new());
    for (s, p) in samples.iter().zip(predictions) {
        let te = metrics::translation_error(p, &s.pose);
        let re = metrics::rotation_error_deg(p, &s.pose);
        ts.push(te);
        rs.push(re);
        let e = by_scene.entry(s.scene.clone()).or_default();
        e.0.push(te);
        e.1.push(re);
    }
    let scenes = by_scene
        .into_iter()
        .map(|(k, (mut t, mut r))| (k, (metrics::median(&mut t), metrics::median(&mut r))))
        .collect();
    (metrics::median(&mut ts), metrics::median(&mut rs), scenes)
}

/// Raw network outputs for every sample of `loader`, in sample order (evaluation mode).
pub fn predict_outputs(net: &mut PoseNet, loader: &Loader) -> Result<Vec<Vec<f32>>> {
    let mut out = Vec::with_capacity(loader.len());
    let k = net.cfg.outputs;
    for batch in loader.epoch(0) {
        let b = batch?;
        let imgs = Tensor::from_vec(&[b.n, 3, b.h, b.w], b.images);
        let y = net.predict(imgs);
        out.extend(y.data().chunks(k).map(|c| c.to_vec()));
    }
    Ok(out)
}

/// Per-sample rows: network outputs, and the last layer's input features.
pub type OutputsAndFeatures = (Vec<Vec<f32>>, Vec<Vec<f32>>);

/// [`predict_outputs`] with each sample's last-layer input features beside its outputs.
pub fn predict_outputs_features(net: &mut PoseNet, loader: &Loader) -> Result<OutputsAndFeatures> {
    let (mut out, mut feats) = (Vec::new(), Vec::new());
    let k = net.cfg.outputs;
    for batch in loader.epoch(0) {
        let b = batch?;
        let imgs = Tensor::from_vec(&[b.n, 3, b.h, b.w], b.images);
        let (y, f) = net.predict_with_features(imgs);
        out.extend(y.data().chunks(k).map(|c| c.to_vec()));
        let fdim = f.len() / b.n.max(1);
        feats.extend(f.data().chunks(fdim).map(|c| c.to_vec()));
    }
    Ok((out, feats))
}

/// The network's part of an optimisation step (after [`Adam::begin_step`]): one Adam update of
/// every trainable parameter with its gradient, in the store's order. [`Trainer::step`] runs
/// it; the PyTorch parity test runs it on PyTorch's step to check the deltas it makes.
pub fn update_network(
    adam: &mut Adam,
    params: &mut crate::params::ParamStore,
    grads: &crate::params::Gradients,
    lr: f64,
    wd: f64,
) -> Result<()> {
    let ids: Vec<_> = params
        .iter()
        .filter(|(_, p)| p.trainable)
        .map(|(id, _)| id)
        .collect();
    for id in ids {
        let g = grads
            .get(id)
            .ok_or_else(|| anyhow!("no gradient reached {}", params.param(id).name))?;
        let name = params.param(id).name.clone();
        adam.update(&name, params.get_mut(id).data_mut(), g.data(), lr, wd);
    }
    Ok(())
}

/// A training run in progress: model, loss, optimiser and data.
pub struct Trainer {
    pub cfg: TrainConfig,
    pub net: PoseNet,
    pub loss: Box<dyn PoseLoss>,
    pub adam: Adam,
    pub train: Loader,
    pub test: Loader,
    /// Epochs completed.
    pub epoch: usize,
    pub history: Vec<EpochMetrics>,
    pub options: RunOptions,
    /// Where a mid-epoch checkpoint left the current epoch (taken by `run`).
    pub progress: Option<EpochProgress>,
    /// The run folder's lock, held from `new` until the trainer is dropped (rank 0 only).
    _lock: Option<RunLock>,
    /// The constant mean-pose predictor on this run's test split, and the split's coverage.
    pub baseline: Baseline,
    /// The ranks of a data-parallel run ([`dist::Local`] for one process).
    pub comm: Arc<dyn Comm>,
    grad_sync: GradSync,
}

fn loader(samples: Vec<Sample>, cfg: &TrainConfig, train: bool) -> Result<Loader> {
    let mut lc = LoaderConfig {
        batch_size: cfg.batch,
        shuffle: train,
        seed: cfg.seed,
        drop_last: false,
        prefetch: 2,
        ..LoaderConfig::default()
    };
    lc.transform.resize = Some(cfg.size);
    lc.transform.seed = cfg.seed;
    if train && cfg.jitter {
        lc.transform.jitter = Some(data::ColorJitter::default());
    }
    let mut l = Loader::new(samples, lc);
    // Small datasets (the synthetic scenes) are decoded once; 7-Scenes streams from disk.
    let (w, h) = (cfg.size * 4 / 3 + 1, cfg.size);
    if !cfg.stream && l.len() * 3 * w * h < (2usize << 30) {
        l.cache_in_memory()?;
    }
    Ok(l)
}

impl Trainer {
    /// A fresh run (or, with `resume`, the state of the checkpoint in `cfg.out`).
    /// Takes the lock of `cfg.out` first: a second trainer on the same folder is refused.
    pub fn new(cfg: TrainConfig, resume: bool) -> Result<Trainer> {
        Trainer::with_comm(cfg, resume, Arc::new(dist::Local))
    }

    /// [`Trainer::new`] as one rank of a data-parallel run: this rank trains on its shard of
    /// every global batch of `cfg.batch` samples (see [`dist`]). Rank 0 alone holds the run
    /// folder's lock (it alone writes there).
    pub fn with_comm(cfg: TrainConfig, resume: bool, comm: Arc<dyn Comm>) -> Result<Trainer> {
        let lock = if comm.is_root() {
            Some(RunLock::acquire(&cfg.out)?)
        } else {
            None
        };
        let ckpt_path = cfg.out.join("checkpoint.safetensors");
        let mut cfg = cfg;
        let ckpt = if resume && ckpt_path.exists() {
            let c = Checkpoint::load(&ckpt_path)?;
            let saved: TrainConfig =
                serde_json::from_value(c.config.clone()).with_context(|| {
                    format!(
                        "{}: the stored training configuration is invalid",
                        ckpt_path.display()
                    )
                })?;
            // The run's shape comes from the checkpoint; only the epoch budget may grow.
            let (epochs, out) = (cfg.epochs, cfg.out.clone());
            cfg = saved;
            cfg.epochs = epochs.max(c.epoch);
            // The folder being resumed is where the run continues, wherever it was first made.
            cfg.out = out;
            Some(c)
        } else {
            None
        };
        if let Some(l) = cfg.loss_lr.filter(|l| !(l.is_finite() && *l > 0.0)) {
            bail!("--loss-lr must be a positive finite number (got {l})");
        }
        if cfg.batch == 0 || cfg.size < 32 {
            bail!(
                "batch must be ≥ 1 and size ≥ 32 (got batch {}, size {})",
                cfg.batch,
                cfg.size
            );
        }
        let mut loss = loss::build(&cfg.loss).map_err(|e| anyhow!(e))?;
        crate::uncertainty::set_floor_init(loss.as_mut(), cfg.floor_init)?;
        let ncfg = PoseNetConfig {
            arch: cfg.arch.clone(),
            hidden: cfg.hidden,
            activation: cfg.activation,
            dropout: cfg.dropout,
            outputs: loss.num_outputs(),
        };
        let mut net = PoseNet::new(&ncfg, cfg.seed).map_err(|e| anyhow!(e))?;
        if cfg.init == Init::Reference {
            init::reference_init(&mut net, cfg.seed);
        }
        let train_s = data::load_split(&cfg.data, &cfg.scenes, Split::Train)?;
        let (train_s, _) = crate::uncertainty::holdout_split(
            train_s,
            cfg.calib_holdout,
            cfg.calib_holdout_blocks,
        )?;
        let test_s = data::load_split(&cfg.data, &cfg.scenes, Split::Test)?;
        if train_s.is_empty() || test_s.is_empty() {
            bail!("{}: the train or test split is empty", cfg.data.display());
        }
        if cfg.batch < comm.size() {
            bail!(
                "the global batch ({}) must be at least the number of ranks ({})",
                cfg.batch,
                comm.size()
            );
        }
        let baseline = Baseline::of(&train_s, &test_s);
        let mut train = loader(train_s, &cfg, true)?;
        train.shard(comm.rank(), comm.size());
        if cfg.sync_bn && comm.size() > 1 {
            let c = Arc::clone(&comm);
            crate::ops::batch_norm::set_channel_reducer(Some(Arc::new(move |b| {
                c.all_reduce_f64(b)
            })));
        }
        let mut t = Trainer {
            baseline,
            train,
            test: loader(test_s, &cfg, false)?,
            cfg,
            loss,
            adam: Adam::new(0.9, 0.999, 1e-8),
            epoch: 0,
            history: Vec::new(),
            options: RunOptions::default(),
            progress: None,
            _lock: lock,
            net,
            grad_sync: GradSync::new(Arc::clone(&comm), GradSync::DEFAULT_BUCKET_BYTES),
            comm,
        };
        if let Some(c) = ckpt {
            t.restore(c)
                .with_context(|| format!("{}: cannot resume", ckpt_path.display()))?;
        } else if let Some(p) = t.cfg.pretrained.clone() {
            let globals = if t.cfg.allow_pickle_globals {
                crate::io::Globals::Any
            } else {
                crate::io::Globals::StateDictOnly
            };
            let w = crate::io::load_weights_with(&p, globals)?;
            t.net
                .load_backbone(&w)
                .map_err(|e| anyhow!("{}: {e}", p.display()))?;
        }
        if t.comm.size() > 1 {
            t.check_same_weights(if t.epoch > 0 {
                "after loading the checkpoint"
            } else {
                "at the start"
            })?;
        }
        Ok(t)
    }

    /// Stops with an error when the ranks' weights (and loss parameters) are not identical.
    pub fn check_same_weights(&self, when: &str) -> Result<()> {
        let lp: Vec<&[f32]> = self.loss.params().iter().map(|p| &p.value[..]).collect();
        let h = dist::weights_hash(&self.net.params, &lp);
        dist::check_same_weights(&*self.comm, h, when)
    }

    fn restore(&mut self, c: Checkpoint) -> Result<()> {
        self.net
            .load_all(&c.model)
            .map_err(|e| anyhow!("checkpoint: {e}"))?;
        for p in self.loss.params_mut() {
            let (_, t) = c
                .loss_params
                .iter()
                .find(|(n, _)| *n == p.name)
                .ok_or_else(|| anyhow!("checkpoint lacks loss parameter {}", p.name))?;
            if t.len() != p.value.len() {
                bail!(
                    "checkpoint: loss parameter {} has {} values, the loss {} needs {}",
                    p.name,
                    t.len(),
                    self.cfg.loss,
                    p.value.len()
                );
            }
            p.value.copy_from_slice(t.data());
        }
        self.adam.t = c.adam_step;
        self.adam.state.clear();
        for ((n, m), (n2, v)) in c.adam_m.iter().zip(&c.adam_v) {
            if n != n2 {
                bail!("checkpoint: Adam moments are out of order at {n}");
            }
            self.adam.state.insert(
                n.clone(),
                Moments {
                    m: m.data().to_vec(),
                    v: v.data().to_vec(),
                },
            );
        }
        self.epoch = c.epoch;
        let ranks = c.extra.get("ranks").map_or("1", String::as_str);
        if ranks != self.comm.size().to_string() && self.comm.is_root() {
            eprintln!(
                "note: the checkpoint was written by a run of {ranks} rank(s), this one has {}: \
                 training goes on, but not bit-identically to an uninterrupted {ranks}-rank run",
                self.comm.size()
            );
        }
        if let Some(h) = c.extra.get("history") {
            self.history = serde_json::from_str(h).context("checkpoint: metrics history")?;
        }
        self.progress = match c.extra.get("epoch_progress") {
            None => None,
            Some(p) => {
                let p: EpochProgress =
                    serde_json::from_str(p).context("checkpoint: `epoch_progress`")?;
                if p.epoch != c.epoch {
                    bail!(
                        "checkpoint: `epoch_progress` is for epoch {} but {} epochs are complete",
                        p.epoch,
                        c.epoch
                    );
                }
                Some(p)
            }
        };
        Ok(())
    }

    /// The whole state; `progress` marks a checkpoint taken inside an epoch.
    fn checkpoint(&self, progress: Option<&EpochProgress>) -> Result<Checkpoint> {
        let mut adam_m = Vec::new();
        let mut adam_v = Vec::new();
        for (n, st) in &self.adam.state {
            // Moments take their parameter's shape (loss parameters are vectors).
            let shape = self
                .net
                .params
                .by_name(n)
                .map(|t| t.shape().to_vec())
                .unwrap_or_else(|| vec![st.m.len()]);
            adam_m.push((n.clone(), Tensor::from_vec(&shape, st.m.clone())));
            adam_v.push((n.clone(), Tensor::from_vec(&shape, st.v.clone())));
        }
        let mut extra = BTreeMap::new();
        extra.insert("history".into(), serde_json::to_string(&self.history)?);
        if let Some(p) = progress {
            extra.insert("epoch_progress".into(), serde_json::to_string(p)?);
        }
        extra.insert("ranks".into(), self.comm.size().to_string());
        Ok(Checkpoint {
            model: self.net.state_dict(),
            loss_params: self
                .loss
                .params()
                .iter()
                .map(|p| {
                    (
                        p.name.clone(),
                        Tensor::from_vec(&[p.value.len()], p.value.clone()),
                    )
                })
                .collect(),
            adam_m,
            adam_v,
            novelty: Vec::new(),
            adam_step: self.adam.t,
            epoch: self.epoch,
            config: serde_json::to_value(&self.cfg)?,
            extra,
        })
    }

    fn save_checkpoint(&self, progress: Option<&EpochProgress>) -> Result<()> {
        guard::trace(|| "checkpoint begin".into());
        self.checkpoint(progress)?
            .save(&self.cfg.out.join("checkpoint.safetensors"))?;
        guard::trace(|| "checkpoint end".into());
        Ok(())
    }

    /// One optimisation step on a batch; returns the batch loss (with the constant).
    ///
    /// If the network's outputs, the loss or any gradient is NaN or infinite, returns a
    /// [`NonFinite`] error before any parameter or optimiser state changes.
    pub fn step(&mut self, b: data::Batch, lr: f64, step_seed: u64) -> Result<f64> {
        let k = self.loss.num_outputs();
        let mut tape = Tape::new();
        let x = tape.input(Tensor::from_vec(&[b.n, 3, b.h, b.w], b.images));
        let out = self.net.forward(&mut tape, x, Mode::Train, step_seed);
        let outv = tape.value(&out).data().to_vec();
        check_finite(|| "the network's output".into(), &outv)?;
        let mut d_out = vec![0.0f32; b.n * k];
        let mut d_params: Vec<Vec<f32>> = self
            .loss
            .params()
            .iter()
            .map(|p| vec![0.0; p.value.len()])
            .collect();
        let mut value = self
            .loss
            .value_and_grad(&outv, &b.poses, &mut d_out, &mut d_params);
        let size = self.comm.size();
        let (grads, d_params) = if size == 1 {
            if !value.is_finite() {
                return Err(NonFinite {
                    what: format!("the loss value ({value})"),
                }
                .into());
            }
            check_finite(|| "the loss gradient w.r.t. the outputs".into(), &d_out)?;
            for (p, g) in self.loss.params().iter().zip(&d_params) {
                check_finite(|| format!("the gradient of {}", p.name), g)?;
            }
            let g = tape.backward(out, Tensor::from_vec(&[b.n, k], d_out), &self.net.params);
            (g, d_params)
        } else {
            // This rank's loss is the mean over its shard; weighted by n·R/m, the mean over
            // ranks of the gradients is the gradient of the mean over the global batch.
            let s = (b.n * size) as f32 / b.global_n as f32;
            if s != 1.0 {
                d_out.iter_mut().for_each(|v| *v *= s);
                d_params.iter_mut().flatten().for_each(|v| *v *= s);
                value *= s as f64;
            }
            // The loss parameters' gradients and the loss are ready first: their own bucket.
            let mut first: Vec<f32> = d_params.iter().flatten().copied().collect();
            first.push(value as f32);
            let first = self.comm.start_all_reduce_f32(first);
            let g0 = self.grad_sync.gradients(&self.net.params);
            let seed = Tensor::from_vec(&[b.n, k], d_out);
            let mut g = tape.backward_into(out, seed, &self.net.params, g0);
            self.grad_sync.finish(&mut g, &self.net.params)?;
            let mut first = first.wait();
            let inv = 1.0 / size as f32;
            value = (first.pop().expect("loss value") * inv) as f64;
            let mut it = first.into_iter();
            for p in d_params.iter_mut() {
                for (d, v) in p.iter_mut().zip(it.by_ref()) {
                    *d = v * inv;
                }
            }
            // Checked after the reduction, which spreads a non-finite value to every rank: all
            // ranks then stop (or skip) together instead of one leaving the others waiting.
            if !value.is_finite() {
                return Err(NonFinite {
                    what: format!("the loss value ({value})"),
                }
                .into());
            }
            for (p, g) in self.loss.params().iter().zip(&d_params) {
                check_finite(|| format!("the gradient of {}", p.name), g)?;
            }
            (g, d_params)
        };
        drop(tape);
        for (id, p) in self.net.params.iter().filter(|(_, p)| p.trainable) {
            if let Some(g) = grads.get(id) {
                check_finite(|| format!("the gradient of {}", p.name), g.data())?;
            }
        }
        let wd = self.cfg.weight_decay;
        self.adam.begin_step();
        update_network(&mut self.adam, &mut self.net.params, &grads, lr, wd)?;
        // The loss parameters are their own group (same decay as in the reference; the same lr
        // unless --loss-lr, scaled by the schedule as the network's is).
        let loss_lr = self.cfg.loss_lr.map_or(lr, |l| l * lr / self.cfg.lr);
        for (p, g) in self.loss.params_mut().iter_mut().zip(&d_params) {
            self.adam.update(&p.name, &mut p.value, g, loss_lr, wd);
        }
        if size > 1 && !self.cfg.sync_bn {
            // Per-rank batch-norm statistics: rank 0's running statistics are everyone's (as
            // DistributedDataParallel broadcasts its buffers).
            self.broadcast_buffers();
        }
        Ok(value + self.loss.constant())
    }

    fn broadcast_buffers(&mut self) {
        let mut buf: Vec<f32> = Vec::new();
        for (_, p) in self.net.params.iter().filter(|(_, p)| !p.trainable) {
            buf.extend_from_slice(p.value.data());
        }
        self.comm.broadcast_f32(&mut buf);
        let mut off = 0;
        for (_, p) in self.net.params.iter_mut().filter(|(_, p)| !p.trainable) {
            let d = p.value.data_mut();
            d.copy_from_slice(&buf[off..off + d.len()]);
            off += d.len();
        }
    }

    /// Evaluates on the test split.
    pub fn evaluate(&mut self) -> Result<(f64, f64, SceneErrors)> {
        let outs = if self.comm.size() == 1 {
            predict_outputs(&mut self.net, &self.test)?
        } else {
            self.predict_sharded()?
        };
        let preds: Vec<crate::Pose> = outs.iter().map(|o| self.loss.predict(o)).collect();
        Ok(median_errors(self.test.samples(), &preds))
    }

    /// This rank's contiguous part of the test split, predicted in batches, gathered from every
    /// rank in rank order (so in sample order).
    fn predict_sharded(&mut self) -> Result<Vec<Vec<f32>>> {
        let k = self.net.cfg.outputs;
        let mine = dist::shard_range(self.test.len(), self.comm.rank(), self.comm.size());
        let idx: Vec<usize> = mine.collect();
        let mut flat = Vec::with_capacity(idx.len() * k);
        for chunk in idx.chunks(self.cfg.batch.max(1)) {
            let b = self.test.batch_of(chunk, 0)?;
            let y = self
                .net
                .predict(Tensor::from_vec(&[b.n, 3, b.h, b.w], b.images));
            flat.extend_from_slice(y.data());
        }
        let all = self.comm.all_gather_f32(&flat);
        Ok(all
            .concat()
            .chunks(k)
            .map(|c| c.to_vec())
            .collect::<Vec<_>>())
    }

    /// Trains from the current epoch (or the mid-epoch position of the checkpoint resumed from)
    /// to `cfg.epochs`, calling `on_epoch` after each. Checkpoints after every epoch and, per
    /// [`RunOptions`], inside epochs; stops on a non-finite loss or gradient unless told to skip.
    pub fn run(&mut self, progress: bool, mut on_epoch: impl FnMut(&EpochMetrics)) -> Result<()> {
        std::fs::create_dir_all(&self.cfg.out)
            .with_context(|| format!("{}: cannot create the run folder", self.cfg.out.display()))?;
        let sched = StepLr {
            step_size: self.cfg.lr_step,
            gamma: self.cfg.lr_gamma,
        };
        // A kill between the checkpoint and the metrics files leaves the metrics one epoch
        // behind; the history in the checkpoint is the truth, so write it out again.
        if !self.history.is_empty() {
            self.write_metrics()?;
        }
        let mut last_save = Instant::now();
        while self.epoch < self.cfg.epochs {
            let e = self.epoch;
            let lr = sched.lr(self.cfg.lr, e);
            let nb = self.train.num_batches();
            let order = self.train.order(e);
            let mut prog = match self.progress.take() {
                None => EpochProgress::start(e, &order),
                Some(p) => {
                    if p.order_fingerprint != guard::fingerprint(&order) || p.step > nb {
                        bail!(
                            "{}: the checkpoint stopped at batch {} of epoch {}, but this build \
                             shuffles that epoch differently (or it has fewer than {} batches)",
                            self.cfg.out.display(),
                            p.step,
                            e + 1,
                            p.step
                        );
                    }
                    p
                }
            };
            let root = self.comm.is_root();
            let waited0 = self.comm.wait_seconds();
            let bar = if progress && root {
                let b = indicatif::ProgressBar::new(self.train.len() as u64);
                b.set_style(
                    indicatif::ProgressStyle::with_template(
                        "epoch {prefix} [{bar:30}] {pos}/{len} img  {per_sec}  ETA {eta}  {msg}",
                    )
                    .expect("template")
                    .progress_chars("=> "),
                );
                b.set_prefix(format!("{}/{}", e + 1, self.cfg.epochs));
                b.set_position((prog.step * self.cfg.batch).min(self.train.len()) as u64);
                b.reset_eta();
                b
            } else {
                indicatif::ProgressBar::hidden()
            };
            let t0 = Instant::now();
            let secs_before = prog.seconds;
            let mut iter = self.train.epoch_from(e, prog.step);
            for bi in prog.step..nb {
                let b = iter
                    .next()
                    .ok_or_else(|| anyhow!("the loader ended early"))??;
                // Images of the global batch (every rank's shard).
                let n = b.global_n;
                let frames = b.indices.clone();
                let seed = self.cfg.seed
                    ^ ((e as u64) << 32)
                    ^ bi as u64
                    ^ ((self.comm.rank() as u64) << 56);
                guard::trace(|| format!("step {} {}", e + 1, bi + 1));
                match self.step(b, lr, seed) {
                    Ok(l) => prog.add_loss(l, n),
                    Err(err) => {
                        let Some(nf) = err.downcast_ref::<NonFinite>() else {
                            return Err(err);
                        };
                        let at = format!("epoch {}, step {} of {nb}", e + 1, bi + 1);
                        let names = self.frame_names(&frames);
                        if !self.options.skip_nonfinite {
                            bail!(
                                "{at}: {nf}; the weights were not updated (the last checkpoint \
                                 in {} is intact). The batch's frames: {names}. Lower the \
                                 learning rate, check these frames' poses, or pass \
                                 --skip-nonfinite to skip such batches (counted in metrics.json)",
                                self.cfg.out.display()
                            );
                        }
                        prog.skipped += 1;
                        bar.suspend(|| eprintln!("warning: {at}: {nf}; batch skipped ({names})"));
                    }
                }
                prog.step = bi + 1;
                bar.inc(n as u64);
                bar.set_message(format!(
                    "loss {:.4}",
                    prog.loss_sum() / prog.images.max(1) as f64
                ));
                let due = match self.options.checkpoint_every {
                    Some(0) => false,
                    Some(k) => prog.step % k == 0,
                    None => {
                        last_save.elapsed().as_secs_f64() >= 60.0 * self.options.checkpoint_minutes
                    }
                };
                if due && prog.step < nb {
                    prog.seconds = secs_before + t0.elapsed().as_secs_f64();
                    if root {
                        self.save_checkpoint(Some(&prog))?;
                    }
                    last_save = Instant::now();
                }
            }
            drop(iter);
            let secs = secs_before + t0.elapsed().as_secs_f64();
            bar.finish_and_clear();
            if self.comm.size() > 1 && root {
                let w = self.comm.wait_seconds() - waited0;
                eprintln!(
                    "rank 0 of {}: {w:.2} s of {secs:.2} s training waiting on communication ({:.1}%)",
                    self.comm.size(),
                    100.0 * w / secs
                );
            }
            guard::trace(|| "eval begin".into());
            let (mt, mr, scenes) = self.evaluate()?;
            guard::trace(|| "eval end".into());
            self.epoch += 1;
            let m = EpochMetrics {
                epoch: self.epoch,
                train_loss: prog.loss_sum() / prog.images.max(1) as f64,
                median_t_m: mt,
                median_r_deg: mr,
                scenes,
                epoch_seconds: secs,
                train_img_per_s: prog.images as f64 / secs,
                skipped_batches: prog.skipped,
            };
            self.history.push(m.clone());
            if self.comm.size() > 1 {
                self.check_same_weights(&format!("after epoch {}", self.epoch))?;
            }
            if root {
                // Checkpoint first: it holds the history, so the metrics can always be rebuilt.
                self.save_checkpoint(None)?;
                self.write_metrics()?;
            }
            last_save = Instant::now();
            on_epoch(&m);
        }
        Ok(())
    }

    /// The image files of a batch, for messages (the first 16, then a count).
    fn frame_names(&self, indices: &[usize]) -> String {
        let s = self.train.samples();
        let mut names: Vec<String> = indices
            .iter()
            .take(16)
            .map(|&i| s[i].image.display().to_string())
            .collect();
        if indices.len() > 16 {
            names.push(format!("… ({} frames in all)", indices.len()));
        }
        names.join(", ")
    }

    /// `metrics.json` (the whole history) and `metrics.csv`, both written atomically.
    fn write_metrics(&self) -> Result<()> {
        let out = &self.cfg.out;
        let json = serde_json::json!({
            "config": self.cfg,
            "loss": self.cfg.loss,
            "epochs": self.history,
            "constant_baseline": self.baseline,
        });
        write_file_atomic(
            &out.join("metrics.json"),
            serde_json::to_string_pretty(&json)?.as_bytes(),
        )?;
        let mut csv = String::from(
            "epoch,train_loss,median_t_m,median_r_deg,epoch_seconds,train_img_per_s\n",
        );
        for m in &self.history {
            csv.push_str(&format!(
                "{},{:.6},{:.6},{:.6},{:.3},{:.3}\n",
                m.epoch,
                m.train_loss,
                m.median_t_m,
                m.median_r_deg,
                m.epoch_seconds,
                m.train_img_per_s
            ));
        }
        write_file_atomic(&out.join("metrics.csv"), csv.as_bytes())
    }
}

/// Writes `bytes` atomically (temporary file, fsync, rename), via the checkpoint writer's helper.
fn write_file_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    crate::io::write_atomic(path, |w| w.write_all(bytes).map_err(Into::into))
}
