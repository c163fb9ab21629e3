//! Training checkpoints: one safetensors file holding everything needed to resume.
//!
//! Layout (format version 1):
//! - tensors `model.<name>` (torchvision names), `loss.<...>` (as is), `adam.m.<name>` and
//!   `adam.v.<name>` (keyed by the parameter's own name: a model or a `loss.` name), and
//!   `novelty.<...>` (data `eval --uncertainty --calibrate` stores for `predict`, not trained);
//! - metadata `format` = `lieposenet-checkpoint`, `format_version` = `1`, `epoch`,
//!   `adam_step`, `config` (JSON) and `extra` (a JSON object of strings).
//!
//! Order within each group is kept (the safetensors writer preserves it).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

use super::error::{CheckpointError, IoError, WriteError};
use super::fs::read_file;
use super::safetensors_io::{parse_safetensors_bytes, safetensors_to_bytes, save_safetensors};
use crate::Tensor;

pub const FORMAT: &str = "lieposenet-checkpoint";
pub(crate) const FORMAT_VERSION: u32 = 1;

const MODEL: &str = "model.";

/// Named tensors borrowed from a checkpoint, in file order.
type TensorRefs<'a> = Vec<(String, &'a Tensor)>;
const LOSS: &str = "loss.";
const ADAM_M: &str = "adam.m.";
const ADAM_V: &str = "adam.v.";
const NOVELTY: &str = "novelty.";

/// `Default`: an empty checkpoint (no tensors, epoch 0, `null` config), for building one up.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Checkpoint {
    /// torchvision names: `conv1.weight`, `bn1.running_var`, `fc.weight`, `pose_head.bias`, …
    pub model: Vec<(String, Tensor)>,
    /// Names start with `loss.`.
    pub loss_params: Vec<(String, Tensor)>,
    /// Adam first and second moments, keyed by the same parameter names.
    pub adam_m: Vec<(String, Tensor)>,
    pub adam_v: Vec<(String, Tensor)>,
    /// Names start with `novelty.`: the training frames' features of
    /// [`crate::uncertainty::FeatureNovelty`], when `eval --uncertainty --calibrate` stored them.
    pub novelty: Vec<(String, Tensor)>,
    pub adam_step: u64,
    /// Epochs completed.
    pub epoch: usize,
    /// The training configuration.
    pub config: serde_json::Value,
    /// Free-form metadata (e.g. rng state, metrics).
    pub extra: BTreeMap<String, String>,
}

impl Checkpoint {
    /// Writes the checkpoint atomically; an existing file at `path` survives any failure.
    pub fn save(&self, path: &Path) -> Result<(), IoError> {
        self.validate().map_err(|problem| IoError::RefusedSave {
            path: path.display().to_string(),
            problem,
        })?;
        let (tensors, meta) = self.parts()?;
        save_safetensors(path, &tensors, &meta)
    }

    /// The bytes [`Checkpoint::save`] would write.
    pub fn to_bytes(&self) -> Result<Vec<u8>, IoError> {
        self.validate().map_err(IoError::RefusedSerialise)?;
        let (tensors, meta) = self.parts()?;
        safetensors_to_bytes(&tensors, &meta)
    }

    /// Named tensors in file order and the metadata map.
    fn parts(&self) -> Result<(TensorRefs<'_>, BTreeMap<String, String>), IoError> {
        let json = |e: serde_json::Error| IoError::Unwritable {
            path: String::new(),
            problem: WriteError::Json(e.to_string()),
        };
        let mut tensors: Vec<(String, &Tensor)> = Vec::new();
        tensors.extend(self.model.iter().map(|(n, t)| (format!("{MODEL}{n}"), t)));
        tensors.extend(self.loss_params.iter().map(|(n, t)| (n.clone(), t)));
        tensors.extend(self.adam_m.iter().map(|(n, t)| (format!("{ADAM_M}{n}"), t)));
        tensors.extend(self.adam_v.iter().map(|(n, t)| (format!("{ADAM_V}{n}"), t)));
        tensors.extend(self.novelty.iter().map(|(n, t)| (n.clone(), t)));
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), FORMAT.to_string());
        meta.insert("format_version".to_string(), FORMAT_VERSION.to_string());
        meta.insert("epoch".to_string(), self.epoch.to_string());
        meta.insert("adam_step".to_string(), self.adam_step.to_string());
        meta.insert(
            "config".to_string(),
            serde_json::to_string(&self.config).map_err(json)?,
        );
        meta.insert(
            "extra".to_string(),
            serde_json::to_string(&self.extra).map_err(json)?,
        );
        Ok((tensors, meta))
    }

    pub fn load(path: &Path) -> Result<Checkpoint, IoError> {
        let bytes = read_file(path)?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// [`Checkpoint::load`] on bytes in memory; `name` is used in error messages.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Checkpoint, IoError> {
        let (tensors, meta) = parse_safetensors_bytes(bytes, name)?;
        Self::from_parts(tensors, &meta, name)
    }

    pub(crate) fn from_parts(
        tensors: Vec<(String, Tensor)>,
        meta: &BTreeMap<String, String>,
        name: &str,
    ) -> Result<Checkpoint, IoError> {
        Self::from_parts_or(tensors, meta).map_err(|problem| IoError::Checkpoint {
            path: name.into(),
            problem,
        })
    }

    /// [`Checkpoint::from_parts`] before the file name is attached.
    fn from_parts_or(
        tensors: Vec<(String, Tensor)>,
        meta: &BTreeMap<String, String>,
    ) -> Result<Checkpoint, CheckpointError> {
        let field = |k: &'static str| meta.get(k).ok_or(CheckpointError::MissingField(k));
        let bad = |what: &'static str, e: &dyn std::fmt::Display| CheckpointError::BadField {
            what,
            reason: e.to_string(),
        };
        let format = meta.get("format").ok_or(CheckpointError::NoFormat)?;
        if format != FORMAT {
            return Err(CheckpointError::WrongFormat(format.clone()));
        }
        let version = field("format_version")?;
        if version.parse::<u32>().ok() != Some(FORMAT_VERSION) {
            return Err(CheckpointError::Version {
                found: version.clone(),
                supported: FORMAT_VERSION,
            });
        }
        let epoch = field("epoch")?
            .parse()
            .map_err(|e: std::num::ParseIntError| bad("bad `epoch`", &e))?;
        let adam_step = field("adam_step")?
            .parse()
            .map_err(|e: std::num::ParseIntError| bad("bad `adam_step`", &e))?;
        let config =
            serde_json::from_str(field("config")?).map_err(|e| bad("`config` is not JSON", &e))?;
        let extra = serde_json::from_str(field("extra")?)
            .map_err(|e| bad("`extra` is not a JSON object of strings", &e))?;
        let mut ck = Checkpoint {
            model: Vec::new(),
            loss_params: Vec::new(),
            adam_m: Vec::new(),
            adam_v: Vec::new(),
            novelty: Vec::new(),
            adam_step,
            epoch,
            config,
            extra,
        };
        for (n, t) in tensors {
            // adam.* before model.*: neither prefix is a prefix of the other, order is cosmetic.
            if let Some(p) = n.strip_prefix(ADAM_M) {
                ck.adam_m.push((p.to_string(), t));
            } else if let Some(p) = n.strip_prefix(ADAM_V) {
                ck.adam_v.push((p.to_string(), t));
            } else if let Some(p) = n.strip_prefix(MODEL) {
                ck.model.push((p.to_string(), t));
            } else if n.starts_with(LOSS) {
                ck.loss_params.push((n, t));
            } else if n.starts_with(NOVELTY) {
                ck.novelty.push((n, t));
            } else {
                return Err(CheckpointError::UnexpectedTensor(n));
            }
        }
        ck.validate()?;
        Ok(ck)
    }

    /// Names unique per group, loss names under `loss.`, and every Adam moment matching a
    /// parameter's name and shape, with `m` and `v` for the same parameters.
    fn validate(&self) -> Result<(), CheckpointError> {
        let mut params: HashMap<&str, &[usize]> = HashMap::new();
        for (group, list) in [("model", &self.model), ("loss", &self.loss_params)] {
            for (n, t) in list.iter() {
                if n.is_empty() {
                    return Err(CheckpointError::EmptyName(group));
                }
                if params.insert(n, t.shape()).is_some() {
                    return Err(CheckpointError::DuplicateParameter(n.clone()));
                }
            }
        }
        if let Some((n, _)) = self.loss_params.iter().find(|(n, _)| !n.starts_with(LOSS)) {
            return Err(CheckpointError::LossPrefix {
                name: n.clone(),
                prefix: LOSS,
            });
        }
        let mut seen = HashSet::new();
        for (n, _) in &self.novelty {
            if !n.starts_with(NOVELTY) {
                return Err(CheckpointError::NoveltyPrefix {
                    name: n.clone(),
                    prefix: NOVELTY,
                });
            }
            if !seen.insert(n.as_str()) {
                return Err(CheckpointError::DuplicateNovelty(n.clone()));
            }
        }
        let mut keys: [HashSet<&str>; 2] = Default::default();
        for (i, (group, list)) in [("adam.m", &self.adam_m), ("adam.v", &self.adam_v)]
            .into_iter()
            .enumerate()
        {
            for (n, t) in list.iter() {
                match params.get(n.as_str()) {
                    None => {
                        return Err(CheckpointError::OrphanMoment {
                            group,
                            name: n.clone(),
                        })
                    }
                    Some(&s) if s != t.shape() => {
                        return Err(CheckpointError::MomentShape {
                            group,
                            name: n.clone(),
                            shape: t.shape().to_vec(),
                            param: s.to_vec(),
                        })
                    }
                    _ => {}
                }
                if !keys[i].insert(n) {
                    return Err(CheckpointError::DuplicateMoment {
                        group,
                        name: n.clone(),
                    });
                }
            }
        }
        if keys[0] != keys[1] {
            return Err(CheckpointError::MomentsDiffer);
        }
        Ok(())
    }
}

pub(crate) fn is_checkpoint_metadata(meta: &BTreeMap<String, String>) -> bool {
    meta.get("format").map(String::as_str) == Some(FORMAT)
}
