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

use anyhow::{anyhow, bail, Result};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::Path;

use super::safetensors_io::{parse_safetensors_bytes, safetensors_to_bytes, save_safetensors};
use crate::Tensor;

pub const FORMAT: &str = "lieposenet-checkpoint";
pub const FORMAT_VERSION: u32 = 1;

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
    pub fn save(&self, path: &Path) -> Result<()> {
        self.validate()
            .map_err(|e| anyhow!("{}: refusing to save checkpoint: {e}", path.display()))?;
        let (tensors, meta) = self.parts()?;
        save_safetensors(path, &tensors, &meta)
    }

    /// The bytes [`Checkpoint::save`] would write.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.validate()
            .map_err(|e| anyhow!("refusing to serialise checkpoint: {e}"))?;
        let (tensors, meta) = self.parts()?;
        safetensors_to_bytes(&tensors, &meta)
    }

    /// Named tensors in file order and the metadata map.
    fn parts(&self) -> Result<(TensorRefs<'_>, BTreeMap<String, String>)> {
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
        meta.insert("config".to_string(), serde_json::to_string(&self.config)?);
        meta.insert("extra".to_string(), serde_json::to_string(&self.extra)?);
        Ok((tensors, meta))
    }

    pub fn load(path: &Path) -> Result<Checkpoint> {
        let bytes =
            std::fs::read(path).map_err(|e| anyhow!("{}: cannot read: {e}", path.display()))?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// [`Checkpoint::load`] on bytes in memory; `name` is used in error messages.
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Checkpoint> {
        let (tensors, meta) = parse_safetensors_bytes(bytes, name)?;
        Self::from_parts(tensors, &meta, name)
    }

    pub(crate) fn from_parts(
        tensors: Vec<(String, Tensor)>,
        meta: &BTreeMap<String, String>,
        name: &str,
    ) -> Result<Checkpoint> {
        let field = |k: &str| {
            meta.get(k)
                .ok_or_else(|| anyhow!("{name}: checkpoint metadata lacks `{k}`"))
        };
        let format = meta.get("format").ok_or_else(|| {
            anyhow!("{name}: not a lieposenet checkpoint (no `format` metadata; a plain state dict? use load_weights)")
        })?;
        if format != FORMAT {
            bail!("{name}: not a lieposenet checkpoint (format `{format}`)");
        }
        let version = field("format_version")?;
        if version.parse::<u32>().ok() != Some(FORMAT_VERSION) {
            bail!("{name}: checkpoint format version `{version}` is not supported (this build reads {FORMAT_VERSION})");
        }
        let epoch = field("epoch")?
            .parse()
            .map_err(|e| anyhow!("{name}: bad `epoch`: {e}"))?;
        let adam_step = field("adam_step")?
            .parse()
            .map_err(|e| anyhow!("{name}: bad `adam_step`: {e}"))?;
        let config = serde_json::from_str(field("config")?)
            .map_err(|e| anyhow!("{name}: `config` is not JSON: {e}"))?;
        let extra = serde_json::from_str(field("extra")?)
            .map_err(|e| anyhow!("{name}: `extra` is not a JSON object of strings: {e}"))?;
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
                bail!("{name}: unexpected tensor `{n}` in checkpoint (not model./loss./adam./novelty.)");
            }
        }
        ck.validate().map_err(|e| anyhow!("{name}: {e}"))?;
        Ok(ck)
    }

    /// Names unique per group, loss names under `loss.`, and every Adam moment matching a
    /// parameter's name and shape, with `m` and `v` for the same parameters.
    fn validate(&self) -> Result<(), String> {
        let mut params: HashMap<&str, &[usize]> = HashMap::new();
        for (group, list) in [("model", &self.model), ("loss", &self.loss_params)] {
            for (n, t) in list.iter() {
                if n.is_empty() {
                    return Err(format!("empty {group} tensor name"));
                }
                if params.insert(n, t.shape()).is_some() {
                    return Err(format!("parameter `{n}` appears twice"));
                }
            }
        }
        if let Some((n, _)) = self.loss_params.iter().find(|(n, _)| !n.starts_with(LOSS)) {
            return Err(format!("loss parameter `{n}` does not start with `{LOSS}`"));
        }
        let mut seen = HashSet::new();
        for (n, _) in &self.novelty {
            if !n.starts_with(NOVELTY) {
                return Err(format!(
                    "novelty tensor `{n}` does not start with `{NOVELTY}`"
                ));
            }
            if !seen.insert(n.as_str()) {
                return Err(format!("novelty tensor `{n}` appears twice"));
            }
        }
        let mut keys: [HashSet<&str>; 2] = Default::default();
        for (i, (group, list)) in [("adam.m", &self.adam_m), ("adam.v", &self.adam_v)]
            .into_iter()
            .enumerate()
        {
            for (n, t) in list.iter() {
                match params.get(n.as_str()) {
                    None => return Err(format!("{group} entry `{n}` names no parameter")),
                    Some(&s) if s != t.shape() => {
                        return Err(format!(
                            "{group} entry `{n}` has shape {:?} but the parameter has {s:?}",
                            t.shape()
                        ))
                    }
                    _ => {}
                }
                if !keys[i].insert(n) {
                    return Err(format!("{group} entry `{n}` appears twice"));
                }
            }
        }
        if keys[0] != keys[1] {
            return Err("adam.m and adam.v cover different parameters".into());
        }
        Ok(())
    }
}

pub(crate) fn is_checkpoint_metadata(meta: &BTreeMap<String, String>) -> bool {
    meta.get("format").map(String::as_str) == Some(FORMAT)
}
