//! ResNet18/34 backbones exactly as torchvision builds them (BasicBlock, 1×1/2 conv + BN
//! downsample, torchvision tensor names), ending in global average pooling.

use super::cli_enum::cli_enum;
use crate::autodiff::{Tape, Var};
use crate::nn::{BatchNorm2d, Conv2d};
use crate::ops::{self, Mode};
use crate::params::ParamStore;
use rand::Rng;

cli_enum! {
    /// Which ResNet; the names are what `--arch` takes and checkpoints store.
    pub enum Arch {
        ResNet18 = "resnet18",
        ResNet34 = "resnet34",
    }
    parse_error = |s| format!("unknown architecture {s:?} (expected resnet18 or resnet34)");
}

impl Arch {
    /// Blocks per stage.
    pub fn layers(self) -> [usize; 4] {
        match self {
            Arch::ResNet18 => [2, 2, 2, 2],
            Arch::ResNet34 => [3, 4, 6, 3],
        }
    }
    /// The same as [`Arch::as_str`] (the older name).
    pub fn name(self) -> &'static str {
        self.as_str()
    }
    /// The same as `s.parse()`.
    pub fn parse(s: &str) -> Result<Arch, String> {
        s.parse()
    }
}

/// torchvision's BasicBlock: conv3×3 → BN → ReLU → conv3×3 → BN, plus the (possibly
/// downsampled) input, → ReLU.
#[derive(Clone, Debug)]
pub struct BasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm2d,
    pub conv2: Conv2d,
    pub bn2: BatchNorm2d,
    pub downsample: Option<(Conv2d, BatchNorm2d)>,
}

impl BasicBlock {
    /// `name` is the block's prefix, e.g. `layer2.0`.
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        c_in: usize,
        c_out: usize,
        stride: usize,
        rng: &mut impl Rng,
    ) -> BasicBlock {
        let conv1 = Conv2d::new(
            store,
            &format!("{name}.conv1"),
            c_in,
            c_out,
            3,
            stride,
            1,
            rng,
        );
        let bn1 = BatchNorm2d::new(store, &format!("{name}.bn1"), c_out);
        let conv2 = Conv2d::new(store, &format!("{name}.conv2"), c_out, c_out, 3, 1, 1, rng);
        let bn2 = BatchNorm2d::new(store, &format!("{name}.bn2"), c_out);
        let downsample = (stride != 1 || c_in != c_out).then(|| {
            (
                Conv2d::new(
                    store,
                    &format!("{name}.downsample.0"),
                    c_in,
                    c_out,
                    1,
                    stride,
                    0,
                    rng,
                ),
                BatchNorm2d::new(store, &format!("{name}.downsample.1"), c_out),
            )
        });
        BasicBlock {
            conv1,
            bn1,
            conv2,
            bn2,
            downsample,
        }
    }

    pub fn forward(&self, tape: &mut Tape, store: &mut ParamStore, x: Var, mode: Mode) -> Var {
        if mode == Mode::Eval && !tape.is_recording() {
            return self.forward_folded(tape, store, x);
        }
        let identity = tape.share(&x);
        let out = self.conv1.forward(tape, store, x);
        let out = ops::batch_norm_relu(tape, store, out, self.bn1.p, mode);
        let out = self.conv2.forward(tape, store, out);
        let identity = match &self.downsample {
            Some((conv, bn)) => {
                let d = conv.forward(tape, store, identity);
                bn.forward(tape, store, d, mode)
            }
            None => identity,
        };
        ops::batch_norm_add_relu(tape, store, out, identity, self.bn2.p, mode)
    }

    /// Inference: every batch-norm folded into its convolution (see `ops::conv_bn_eval`).
    fn forward_folded(&self, tape: &mut Tape, store: &ParamStore, x: Var) -> Var {
        let identity = tape.share(&x);
        let conv1 = self.conv1.with_bn(&self.bn1);
        let out = ops::conv_bn_eval(tape, store, x, conv1, None, true);
        let identity = match &self.downsample {
            Some((conv, bn)) => {
                ops::conv_bn_eval(tape, store, identity, conv.with_bn(bn), None, false)
            }
            None => identity,
        };
        let conv2 = self.conv2.with_bn(&self.bn2);
        ops::conv_bn_eval(tape, store, out, conv2, Some(identity), true)
    }
}

/// The convolutional trunk: stem, four stages, global average pool → `[N, 512]`.
#[derive(Clone, Debug)]
pub struct ResNet {
    pub arch: Arch,
    pub conv1: Conv2d,
    pub bn1: BatchNorm2d,
    pub stages: Vec<Vec<BasicBlock>>,
}

impl ResNet {
    pub const FEATURES: usize = 512;

    pub fn new(store: &mut ParamStore, arch: Arch, rng: &mut impl Rng) -> ResNet {
        let conv1 = Conv2d::new(store, "conv1", 3, 64, 7, 2, 3, rng);
        let bn1 = BatchNorm2d::new(store, "bn1", 64);
        let widths = [64, 128, 256, 512];
        let mut c_in = 64;
        let mut stages = Vec::new();
        for (s, (&blocks, &c_out)) in arch.layers().iter().zip(&widths).enumerate() {
            let stride = if s == 0 { 1 } else { 2 };
            let stage = (0..blocks)
                .map(|b| {
                    let blk = BasicBlock::new(
                        store,
                        &format!("layer{}.{b}", s + 1),
                        if b == 0 { c_in } else { c_out },
                        c_out,
                        if b == 0 { stride } else { 1 },
                        rng,
                    );
                    blk
                })
                .collect();
            stages.push(stage);
            c_in = c_out;
        }
        ResNet {
            arch,
            conv1,
            bn1,
            stages,
        }
    }

    /// Stem only: conv1 → bn1 → ReLU → max-pool 3×3/2/1.
    pub fn stem(&self, tape: &mut Tape, store: &mut ParamStore, x: Var, mode: Mode) -> Var {
        if mode == Mode::Eval && !tape.is_recording() {
            let conv1 = self.conv1.with_bn(&self.bn1);
            return ops::conv_bn_relu_maxpool_eval(tape, store, x, conv1, (3, 2, 1));
        }
        let x = self.conv1.forward(tape, store, x);
        let x = ops::batch_norm_relu(tape, store, x, self.bn1.p, mode);
        ops::max_pool2d(tape, x, 3, 2, 1)
    }

    /// Runs the stem and the first `stages` stages (0..=4), returning the feature map.
    pub fn forward_stages(
        &self,
        tape: &mut Tape,
        store: &mut ParamStore,
        x: Var,
        mode: Mode,
        stages: usize,
    ) -> Var {
        let mut x = self.stem(tape, store, x, mode);
        for stage in &self.stages[..stages] {
            for blk in stage {
                x = blk.forward(tape, store, x, mode);
            }
        }
        x
    }

    /// Image batch `[N, 3, H, W]` → pooled features `[N, 512]`.
    pub fn forward(&self, tape: &mut Tape, store: &mut ParamStore, x: Var, mode: Mode) -> Var {
        let x = self.forward_stages(tape, store, x, mode, 4);
        ops::global_avg_pool(tape, x)
    }
}
