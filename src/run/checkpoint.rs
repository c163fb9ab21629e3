//! Saving and restoring a run: the checkpoint (weights, optimiser, loss parameters, position)
//! and the metrics files, each written atomically.

use super::error::{Result, RunError};
use super::guard::{self, EpochProgress};
use super::metrics_file::{MetricsFile, METRICS_FILE};
use super::trainer::Trainer;
use crate::io::Checkpoint;
use crate::optim::Moments;
use crate::tensor::Tensor;
use std::collections::BTreeMap;
use std::path::Path;

impl Trainer {
    pub(super) fn restore(&mut self, c: Checkpoint) -> Result<()> {
        self.net
            .load_all(&c.model)
            .map_err(RunError::CheckpointWeights)?;
        for p in self.loss.params_mut() {
            let (_, t) = c
                .loss_params
                .iter()
                .find(|(n, _)| *n == p.name)
                .ok_or_else(|| RunError::MissingLossParam(p.name.clone()))?;
            if t.len() != p.value.len() {
                return Err(RunError::LossParamSize {
                    at: "checkpoint".into(),
                    name: p.name.clone(),
                    got: t.len(),
                    loss: self.cfg.loss.to_string(),
                    need: p.value.len(),
                });
            }
            p.value.copy_from_slice(t.data());
        }
        self.adam.t = c.adam_step;
        self.adam.state.clear();
        for ((n, m), (n2, v)) in c.adam_m.iter().zip(&c.adam_v) {
            if n != n2 {
                return Err(RunError::AdamOrder(n.clone()));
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
            self.history = serde_json::from_str(h).map_err(|source| RunError::CheckpointJson {
                what: "metrics history",
                source,
            })?;
        }
        self.progress = match c.extra.get("epoch_progress") {
            None => None,
            Some(p) => {
                let p: EpochProgress =
                    serde_json::from_str(p).map_err(|source| RunError::CheckpointJson {
                        what: "`epoch_progress`",
                        source,
                    })?;
                if p.epoch != c.epoch {
                    return Err(RunError::ProgressEpoch {
                        progress: p.epoch,
                        complete: c.epoch,
                    });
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

    pub(super) fn save_checkpoint(&self, progress: Option<&EpochProgress>) -> Result<()> {
        // Which checkpoint, as `EPOCH STEP` (1-based, like the step events) or `EPOCH end`: a
        // fault test can then stop at one checkpoint of the run, not at the nth it happens to see.
        let at = match progress {
            Some(p) => format!("{} {}", p.epoch + 1, p.step),
            None => format!("{} end", self.epoch),
        };
        guard::trace(|| format!("checkpoint begin {at}"));
        self.checkpoint(progress)?
            .save(&self.cfg.out.join("checkpoint.safetensors"))?;
        guard::trace(|| format!("checkpoint end {at}"));
        Ok(())
    }
    /// `metrics.json` (the whole history) and `metrics.csv`, both written atomically.
    pub(super) fn write_metrics(&self) -> Result<()> {
        let out = &self.cfg.out;
        let file = MetricsFile {
            config: &self.cfg,
            loss: self.cfg.loss.to_string(),
            epochs: self.history.clone(),
            constant_baseline: Some(self.baseline.clone()),
        };
        write_file_atomic(&out.join(METRICS_FILE), file.to_json()?.as_bytes())?;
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
    Ok(crate::io::write_atomic(path, |w| w.write_all(bytes))?)
}
