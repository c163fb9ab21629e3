//! PoseNet: a ResNet trunk, global average pool, then `fc` (512→hidden) → activation → dropout
//! → `pose_head` (hidden→K). `hidden = 0` gives the paper text's single layer 512→K.

use super::cli_enum::cli_enum;
use super::resnet::{Arch, ResNet};
use crate::autodiff::{Tape, Var};
use crate::nn::Linear;
use crate::ops::{self, Mode};
use crate::params::ParamStore;
use crate::tensor::Tensor;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

cli_enum! {
    /// The hidden layer's non-linearity; the names are what `--activation` takes and
    /// checkpoints store.
    pub enum Activation {
        Relu = "relu",
        Tanh = "tanh",
    }
    parse_error = |s| format!("unknown activation {s:?} (expected relu or tanh)");
}

/// Everything that fixes the network's shape and initial weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseNetConfig {
    pub arch: Arch,
    pub hidden: usize,
    pub activation: Activation,
    pub dropout: f32,
    pub outputs: usize,
}

impl Default for PoseNetConfig {
    fn default() -> Self {
        PoseNetConfig {
            arch: Arch::ResNet34,
            hidden: 2048,
            activation: Activation::Relu,
            dropout: 0.0,
            outputs: 28,
        }
    }
}

/// The pose-regression network with its parameters.
#[derive(Clone, Debug)]
pub struct PoseNet {
    pub cfg: PoseNetConfig,
    pub params: ParamStore,
    pub backbone: ResNet,
    pub fc: Option<Linear>,
    pub pose_head: Linear,
}

impl PoseNet {
    /// Builds the network with torchvision's initialisation from `seed`.
    pub fn new(cfg: &PoseNetConfig, seed: u64) -> Result<PoseNet, String> {
        let arch = cfg.arch;
        if !(0.0..1.0).contains(&cfg.dropout) {
            return Err(format!("dropout must be in [0, 1), got {}", cfg.dropout));
        }
        if cfg.outputs == 0 {
            return Err("the pose head needs at least one output".into());
        }
        let mut rng = StdRng::seed_from_u64(seed);
        let mut params = ParamStore::new();
        let backbone = ResNet::new(&mut params, arch, &mut rng);
        let (fc, head_in) = if cfg.hidden > 0 {
            (
                Some(Linear::new(
                    &mut params,
                    "fc",
                    ResNet::FEATURES,
                    cfg.hidden,
                    &mut rng,
                )),
                cfg.hidden,
            )
        } else {
            (None, ResNet::FEATURES)
        };
        let pose_head = Linear::new(&mut params, "pose_head", head_in, cfg.outputs, &mut rng);
        Ok(PoseNet {
            cfg: cfg.clone(),
            params,
            backbone,
            fc,
            pose_head,
        })
    }

    /// Images `[N, 3, H, W]` → raw outputs `[N, K]`. `seed` drives dropout (per step).
    pub fn forward(&mut self, tape: &mut Tape, x: Var, mode: Mode, seed: u64) -> Var {
        self.forward_inner(tape, x, mode, seed, false).0
    }

    /// The forward pass; with `keep`, also a copy of the features the last layer reads (the
    /// hidden layer's activations, or the pooled trunk features when `hidden = 0`).
    fn forward_inner(
        &mut self,
        tape: &mut Tape,
        x: Var,
        mode: Mode,
        seed: u64,
        keep: bool,
    ) -> (Var, Option<Tensor>) {
        let feat = self.backbone.forward(tape, &mut self.params, x, mode);
        let h = match &self.fc {
            Some(fc) => {
                let h = fc.forward(tape, &self.params, feat);
                let h = match self.cfg.activation {
                    Activation::Relu => ops::relu(tape, h),
                    Activation::Tanh => ops::tanh(tape, h),
                };
                ops::dropout(tape, h, self.cfg.dropout, mode, seed)
            }
            None => feat,
        };
        let kept = keep.then(|| tape.value(&h).clone());
        (self.pose_head.forward(tape, &self.params, h), kept)
    }

    /// Inference on a batch: evaluation mode, nothing recorded. Returns `[N, K]`.
    pub fn predict(&mut self, images: Tensor) -> Tensor {
        let mut tape = Tape::inference();
        let x = tape.input(images);
        let out = self.forward(&mut tape, x, Mode::Eval, 0);
        tape.take_or_clone(&out)
    }

    /// [`PoseNet::predict`] that also returns the last layer's input features `[N, F]`
    /// (F = hidden, or 512 without a hidden layer): what `eval --uncertainty` measures novelty in.
    pub fn predict_with_features(&mut self, images: Tensor) -> (Tensor, Tensor) {
        let mut tape = Tape::inference();
        let x = tape.input(images);
        let (out, feat) = self.forward_inner(&mut tape, x, Mode::Eval, 0, true);
        let feat = feat.expect("features kept");
        (tape.take_or_clone(&out), feat)
    }

    /// Loads ImageNet backbone weights (a torchvision state dict): every backbone tensor must be
    /// present; the file's classifier `fc.*` (512→1000) and `num_batches_tracked` counters are
    /// ignored, and the head keeps its fresh initialisation.
    pub fn load_backbone(&mut self, tensors: &[(String, Tensor)]) -> Result<(), String> {
        let backbone: Vec<(String, Tensor)> = tensors
            .iter()
            .filter(|(n, _)| !n.starts_with("fc.") && !n.ends_with("num_batches_tracked"))
            .cloned()
            .collect();
        let unused = self.params.load_named(&backbone, &|n: &str| {
            n.starts_with("fc.") || n.starts_with("pose_head.")
        })?;
        if !unused.is_empty() {
            return Err(format!(
                "{} tensors in the file are not part of a {} backbone, e.g. {}",
                unused.len(),
                self.cfg.arch,
                unused[..unused.len().min(5)].join(", ")
            ));
        }
        Ok(())
    }

    /// Loads a complete state dict (our own checkpoints): every tensor must be present.
    pub fn load_all(&mut self, tensors: &[(String, Tensor)]) -> Result<(), String> {
        let unused = self.params.load_named(tensors, &|_| false)?;
        let unexpected: Vec<&String> = unused
            .iter()
            .filter(|n| !n.ends_with("num_batches_tracked"))
            .collect();
        if !unexpected.is_empty() {
            return Err(format!(
                "unexpected tensors for this model, e.g. {}",
                unexpected
                    .iter()
                    .take(5)
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        Ok(())
    }

    /// All named tensors, in registration order (torchvision's order for the backbone).
    pub fn state_dict(&self) -> Vec<(String, Tensor)> {
        self.params
            .iter()
            .map(|(_, p)| (p.name.clone(), p.value.clone()))
            .collect()
    }
}
