//! The [`Trainer`]: model, loss, optimiser and data of a run in progress, and one step.

use super::config::{RunOptions, TrainConfig};
use super::dist::{self, Comm, GradSync};
use super::error::{Result, RunError};
use super::guard::{check_finite, EpochProgress, NonFinite};
use super::infer::{predict_outputs, update_network};
use super::lock::RunLock;
use super::metrics_file::EpochMetrics;
use crate::autodiff::Tape;
use crate::baseline::Baseline;
use crate::data::{self, Loader, LoaderConfig, Sample, Split};
use crate::io::Checkpoint;
use crate::loss::PoseLoss;
use crate::metrics::{median_errors, SceneErrors};
use crate::model::{init, Init, PoseNet};
use crate::ops::weight_cache::WeightCacheScope;
use crate::ops::{ChannelReducerGuard, Mode};
use crate::optim::Adam;
use crate::tensor::Tensor;
use std::path::{Path, PathBuf};
use std::sync::Arc;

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
    /// Process-wide state this run set, released when it drops: the cross-rank batch-norm
    /// reducer (`--sync-bn`) and the prepared inference weights of its evaluations.
    _channel_reducer: Option<ChannelReducerGuard>,
    _weight_cache: WeightCacheScope,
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
        // The folders this call will create: `out` and any missing parents.
        let created: Vec<PathBuf> = if comm.is_root() {
            cfg.out
                .ancestors()
                .take_while(|p| !p.as_os_str().is_empty() && !p.exists())
                .map(Path::to_path_buf)
                .collect()
        } else {
            Vec::new()
        };
        let lock = if comm.is_root() {
            Some(RunLock::acquire(&cfg.out)?)
        } else {
            None
        };
        let built = Trainer::build(cfg, resume, comm, lock);
        if built.is_err() && !created.is_empty() {
            // Bad data or settings leave no trace: the folders this call created hold only
            // the lock (`remove_dir` refuses a folder that holds anything else).
            let _ = std::fs::remove_file(created[0].join(super::lock::LOCK_FILE));
            for d in &created {
                let _ = std::fs::remove_dir(d);
            }
        }
        built
    }

    fn build(
        cfg: TrainConfig,
        resume: bool,
        comm: Arc<dyn Comm>,
        lock: Option<RunLock>,
    ) -> Result<Trainer> {
        let ckpt_path = cfg.out.join("checkpoint.safetensors");
        let mut cfg = cfg;
        let ckpt = if resume && ckpt_path.exists() {
            let c = Checkpoint::load(&ckpt_path)?;
            let saved: TrainConfig =
                serde_json::from_value(c.config.clone()).map_err(|source| {
                    RunError::StoredJson {
                        path: ckpt_path.clone(),
                        what: "the stored training configuration is invalid",
                        source,
                    }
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
        super::precision::apply(cfg.precision)?;
        if let Some(l) = cfg.loss_lr.filter(|l| !(l.is_finite() && *l > 0.0)) {
            return Err(RunError::LossLr(l));
        }
        if cfg.batch == 0 || cfg.size < 32 {
            return Err(RunError::BatchOrSize {
                batch: cfg.batch,
                size: cfg.size,
            });
        }
        let mut loss = cfg.loss.build();
        crate::loss::set_floor_init(loss.as_mut(), cfg.floor_init)?;
        let mut net =
            PoseNet::new(&cfg.network(loss.num_outputs()), cfg.seed).map_err(RunError::Network)?;
        if cfg.init == Init::Reference {
            init::reference_init(&mut net, cfg.seed);
        }
        let layout = cfg.layout();
        let train_s = data::load_split_with(&cfg.data, &cfg.scenes, Split::Train, &layout)?;
        let (mut train_s, _) =
            crate::data::holdout_split(train_s, cfg.calib_holdout, cfg.calib_holdout_blocks)?;
        train_s.retain(|s| {
            !cfg.exclude_recordings
                .iter()
                .any(|(scene, seq)| *scene == s.scene && *seq == s.seq)
        });
        let test_s = data::load_split_with(&cfg.data, &cfg.scenes, Split::Test, &layout)?;
        if train_s.is_empty() || test_s.is_empty() {
            return Err(RunError::EmptySplit { data: cfg.data });
        }
        if cfg.batch < comm.size() {
            return Err(RunError::BatchBelowRanks {
                batch: cfg.batch,
                ranks: comm.size(),
            });
        }
        let baseline = Baseline::of(&train_s, &test_s);
        let mut train = loader(train_s, &cfg, true)?;
        train.shard(comm.rank(), comm.size());
        // Batch-norm statistics over every rank's shard, for as long as this trainer lives.
        let channel_reducer = (cfg.sync_bn && comm.size() > 1).then(|| {
            let c = Arc::clone(&comm);
            ChannelReducerGuard::install(Arc::new(move |b: &mut [f64]| c.all_reduce_f64(b)))
        });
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
            _channel_reducer: channel_reducer,
            _weight_cache: WeightCacheScope::new(),
            net,
            grad_sync: GradSync::new(Arc::clone(&comm), GradSync::DEFAULT_BUCKET_BYTES),
            comm,
        };
        if let Some(c) = ckpt {
            t.restore(c).map_err(|e| RunError::Resume {
                path: ckpt_path,
                source: Box::new(e),
            })?;
        } else if let Some(p) = t.cfg.pretrained.clone() {
            let globals = if t.cfg.allow_pickle_globals {
                crate::io::Globals::Any
            } else {
                crate::io::Globals::StateDictOnly
            };
            let w = crate::io::load_weights_with(&p, globals)?;
            t.net
                .load_backbone(&w)
                .map_err(|reason| RunError::Weights { path: p, reason })?;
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
}

impl Trainer {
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
}
