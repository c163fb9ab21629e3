//! The training loop: data → PoseNet on a tape → closed-form pose loss → backward → Adam,
//! with per-epoch evaluation on the test split, metrics files and atomic checkpoints.

use crate::autodiff::Tape;
use crate::data::{self, Loader, LoaderConfig, Sample, Split};
use crate::io::Checkpoint;
use crate::loss::{self, PoseLoss};
use crate::metrics;
use crate::model::{Activation, PoseNet, PoseNetConfig};
use crate::ops::Mode;
use crate::optim::{Adam, Moments, StepLr};
use crate::tensor::Tensor;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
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
    /// StepLR: halve (`lr_gamma`) every `lr_step` epochs; 0 = constant.
    pub lr_step: usize,
    pub lr_gamma: f64,
    pub jitter: bool,
    pub out: PathBuf,
    /// lie-full: initial value of the learned variance floor `loss.base` (None: the loss's own
    /// default, the reference's −3). See `uncertainty.rs` for why the CLI starts it lower.
    #[serde(default)]
    pub floor_init: Option<f32>,
    /// Share of each training sequence (its last frames) kept out of training, for fitting the
    /// covariance calibration (`eval --uncertainty --calibrate`); 0 trains on everything.
    #[serde(default)]
    pub calib_holdout: f64,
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
            lr_step: 0,
            lr_gamma: 0.5,
            jitter: false,
            out: PathBuf::from("runs/run"),
            floor_init: None,
            calib_holdout: 0.0,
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
    if l.len() * 3 * w * h < (2usize << 30) {
        l.cache_in_memory()?;
    }
    Ok(l)
}

impl Trainer {
    /// A fresh run (or, with `resume`, the state of the checkpoint in `cfg.out`).
    pub fn new(cfg: TrainConfig, resume: bool) -> Result<Trainer> {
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
            let epochs = cfg.epochs;
            cfg = saved;
            cfg.epochs = epochs.max(c.epoch);
            Some(c)
        } else {
            None
        };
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
        let net = PoseNet::new(&ncfg, cfg.seed).map_err(|e| anyhow!(e))?;
        let train_s = data::load_split(&cfg.data, &cfg.scenes, Split::Train)?;
        let (train_s, _) = crate::uncertainty::holdout_split(train_s, cfg.calib_holdout)?;
        let test_s = data::load_split(&cfg.data, &cfg.scenes, Split::Test)?;
        if train_s.is_empty() || test_s.is_empty() {
            bail!("{}: the train or test split is empty", cfg.data.display());
        }
        let mut t = Trainer {
            train: loader(train_s, &cfg, true)?,
            test: loader(test_s, &cfg, false)?,
            cfg,
            loss,
            adam: Adam::new(0.9, 0.999, 1e-8),
            epoch: 0,
            history: Vec::new(),
            net,
        };
        if let Some(c) = ckpt {
            t.restore(c)
                .with_context(|| format!("{}: cannot resume", ckpt_path.display()))?;
        } else if let Some(p) = t.cfg.pretrained.clone() {
            let w = crate::io::load_weights(&p)?;
            t.net
                .load_backbone(&w)
                .map_err(|e| anyhow!("{}: {e}", p.display()))?;
        }
        Ok(t)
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
                bail!("checkpoint: loss parameter {} has the wrong size", p.name);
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
        if let Some(h) = c.extra.get("history") {
            self.history = serde_json::from_str(h).context("checkpoint: metrics history")?;
        }
        Ok(())
    }

    fn checkpoint(&self) -> Result<Checkpoint> {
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
            adam_step: self.adam.t,
            epoch: self.epoch,
            config: serde_json::to_value(&self.cfg)?,
            extra,
        })
    }

    /// One optimisation step on a batch; returns the batch loss (with the constant).
    pub fn step(&mut self, b: data::Batch, lr: f64, step_seed: u64) -> Result<f64> {
        let k = self.loss.num_outputs();
        let mut tape = Tape::new();
        let x = tape.input(Tensor::from_vec(&[b.n, 3, b.h, b.w], b.images));
        let out = self.net.forward(&mut tape, x, Mode::Train, step_seed);
        let outv = tape.value(&out).data().to_vec();
        if outv.iter().any(|v| !v.is_finite()) {
            bail!("the network produced non-finite outputs (diverged); lower the learning rate");
        }
        let mut d_out = vec![0.0f32; b.n * k];
        let mut d_params: Vec<Vec<f32>> = self
            .loss
            .params()
            .iter()
            .map(|p| vec![0.0; p.value.len()])
            .collect();
        let value = self
            .loss
            .value_and_grad(&outv, &b.poses, &mut d_out, &mut d_params);
        let grads = tape.backward(out, Tensor::from_vec(&[b.n, k], d_out), &self.net.params);
        drop(tape);
        let wd = self.cfg.weight_decay;
        self.adam.begin_step();
        let ids: Vec<_> = self
            .net
            .params
            .iter()
            .filter(|(_, p)| p.trainable)
            .map(|(id, _)| id)
            .collect();
        for id in ids {
            let g = grads
                .get(id)
                .ok_or_else(|| anyhow!("no gradient reached {}", self.net.params.param(id).name))?;
            let name = self.net.params.param(id).name.clone();
            self.adam.update(
                &name,
                self.net.params.get_mut(id).data_mut(),
                g.data(),
                lr,
                wd,
            );
        }
        // The loss parameters are their own group (same lr and decay, as in the reference).
        for (p, g) in self.loss.params_mut().iter_mut().zip(&d_params) {
            self.adam.update(&p.name, &mut p.value, g, lr, wd);
        }
        Ok(value + self.loss.constant())
    }

    /// Evaluates on the test split.
    pub fn evaluate(&mut self) -> Result<(f64, f64, SceneErrors)> {
        let outs = predict_outputs(&mut self.net, &self.test)?;
        let preds: Vec<crate::Pose> = outs.iter().map(|o| self.loss.predict(o)).collect();
        Ok(median_errors(self.test.samples(), &preds))
    }

    /// Trains from the current epoch to `cfg.epochs`, calling `on_epoch` after each.
    pub fn run(&mut self, progress: bool, mut on_epoch: impl FnMut(&EpochMetrics)) -> Result<()> {
        std::fs::create_dir_all(&self.cfg.out)
            .with_context(|| format!("{}: cannot create the run folder", self.cfg.out.display()))?;
        let sched = StepLr {
            step_size: self.cfg.lr_step,
            gamma: self.cfg.lr_gamma,
        };
        while self.epoch < self.cfg.epochs {
            let e = self.epoch;
            let lr = sched.lr(self.cfg.lr, e);
            let nb = self.train.num_batches();
            let bar = if progress {
                let b = indicatif::ProgressBar::new(self.train.len() as u64);
                b.set_style(
                    indicatif::ProgressStyle::with_template(
                        "epoch {prefix} [{bar:30}] {pos}/{len} img  {per_sec}  ETA {eta}  {msg}",
                    )
                    .expect("template")
                    .progress_chars("=> "),
                );
                b.set_prefix(format!("{}/{}", e + 1, self.cfg.epochs));
                b
            } else {
                indicatif::ProgressBar::hidden()
            };
            let t0 = Instant::now();
            let (mut loss_sum, mut n_img) = (0.0, 0usize);
            let mut iter = self.train.epoch(e);
            for bi in 0..nb {
                let b = iter
                    .next()
                    .ok_or_else(|| anyhow!("the loader ended early"))??;
                let n = b.n;
                let seed = self.cfg.seed ^ ((e as u64) << 32) ^ bi as u64;
                let l = self.step(b, lr, seed)?;
                loss_sum += l * n as f64;
                n_img += n;
                bar.inc(n as u64);
                bar.set_message(format!("loss {:.4}", loss_sum / n_img as f64));
            }
            drop(iter);
            let secs = t0.elapsed().as_secs_f64();
            bar.finish_and_clear();
            let (mt, mr, scenes) = self.evaluate()?;
            self.epoch += 1;
            let m = EpochMetrics {
                epoch: self.epoch,
                train_loss: loss_sum / n_img.max(1) as f64,
                median_t_m: mt,
                median_r_deg: mr,
                scenes,
                epoch_seconds: secs,
                train_img_per_s: n_img as f64 / secs,
            };
            self.history.push(m.clone());
            self.write_metrics()?;
            self.checkpoint()?
                .save(&self.cfg.out.join("checkpoint.safetensors"))?;
            on_epoch(&m);
        }
        Ok(())
    }

    /// `metrics.json` (the whole history) and `metrics.csv`, both written atomically.
    fn write_metrics(&self) -> Result<()> {
        let out = &self.cfg.out;
        let json = serde_json::json!({ "config": self.cfg, "loss": self.cfg.loss, "epochs": self.history });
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
