//! Weight initialisations beside torchvision's (which `PoseNet::new` applies).
//!
//! [`Init::Torchvision`]: convolutions Kaiming-normal with fan-out and the ReLU gain
//! (std = √(2 / (c_out·k·k))), linear layers PyTorch's default (weight and bias uniform in
//! ±1/√fan_in), batch-norm γ = 1, β = 0.
//!
//! [`Init::Reference`]: what the paper's reference code does when training from scratch — every
//! convolution and linear layer Kaiming-normal with fan-in and the ReLU gain
//! (std = √(2 / fan_in), fan_in = c_in·k·k or n_in), every linear bias zero; batch-norm as above.

use super::cli_enum::cli_enum;
use super::posenet::PoseNet;
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

cli_enum! {
    /// Which initialisation a run starts from; the names are what `--init` takes and
    /// checkpoints store.
    #[derive(Default)]
    pub enum Init {
        #[default]
        Torchvision = "torchvision",
        Reference = "reference",
    }
    parse_error = |s| format!("unknown initialisation {s:?} (expected torchvision or reference)");
}

impl Init {
    /// The user-visible names, in [`Init::ALL`]'s order (a clap `value_parser` list).
    pub const NAMES: [&'static str; 2] = [Init::ALL[0].as_str(), Init::ALL[1].as_str()];

    /// The same as `s.parse()`.
    pub fn parse(s: &str) -> Result<Init, String> {
        s.parse()
    }
}

/// Re-initialises `net` with the reference code's from-scratch scheme (see the module docs),
/// drawing from `seed`. Convolution weights are the 4-D `*.weight` tensors, linear weights the
/// 2-D ones; a `*.bias` whose weight is 2-D is a linear bias and becomes zero.
pub(crate) fn reference_init(net: &mut PoseNet, seed: u64) {
    let mut rng = StdRng::seed_from_u64(seed ^ 0x5EED_1A17);
    let linear_biases: Vec<String> = net
        .params
        .iter()
        .filter(|(_, p)| p.name.ends_with(".weight") && p.value.shape().len() == 2)
        .map(|(_, p)| format!("{}.bias", p.name.trim_end_matches(".weight")))
        .collect();
    for (_, p) in net.params.iter_mut() {
        let shape = p.value.shape().to_vec();
        if p.name.ends_with(".weight") && (shape.len() == 4 || shape.len() == 2) {
            let fan_in: usize = shape[1..].iter().product();
            let normal = Normal::new(0.0, (2.0 / fan_in as f64).sqrt()).expect("finite std");
            for v in p.value.data_mut() {
                *v = normal.sample(&mut rng) as f32;
            }
        } else if linear_biases.contains(&p.name) {
            p.value.data_mut().fill(0.0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::posenet::PoseNetConfig;

    fn std_of(v: &[f32]) -> f64 {
        let n = v.len() as f64;
        let m = v.iter().map(|&x| x as f64).sum::<f64>() / n;
        (v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n).sqrt()
    }

    #[test]
    fn reference_init_is_kaiming_fan_in_with_zero_biases() {
        let cfg = PoseNetConfig {
            arch: crate::model::resnet::Arch::ResNet18,
            hidden: 256,
            outputs: 7,
            ..PoseNetConfig::default()
        };
        let mut net = PoseNet::new(&cfg, 3).unwrap();
        reference_init(&mut net, 3);
        let get = |n: &str| net.params.by_name(n).unwrap().data().to_vec();
        // conv1: 64×3×7×7, fan-in 147; layer4 3×3 convs: fan-in 512·9; fc: 512; head: 256.
        for (name, fan_in) in [
            ("conv1.weight", 147.0),
            ("layer4.1.conv2.weight", 4608.0),
            ("fc.weight", 512.0),
            ("pose_head.weight", 256.0),
        ] {
            let s = std_of(&get(name));
            let want = (2.0f64 / fan_in).sqrt();
            assert!((s / want - 1.0).abs() < 0.1, "{name}: std {s}, want {want}");
        }
        assert!(get("fc.bias").iter().all(|&v| v == 0.0));
        assert!(get("pose_head.bias").iter().all(|&v| v == 0.0));
        // Batch-norm untouched.
        assert!(get("bn1.weight").iter().all(|&v| v == 1.0));
        assert!(get("layer1.0.bn1.bias").iter().all(|&v| v == 0.0));
        // Same seed, same weights; torchvision's conv std (fan-out) differs from fan-in where
        // c_in ≠ c_out: conv1 has fan-out 64·49 = 3136.
        let mut again = PoseNet::new(&cfg, 3).unwrap();
        let tv = std_of(again.params.by_name("conv1.weight").unwrap().data());
        assert!((tv / (2.0f64 / 3136.0).sqrt() - 1.0).abs() < 0.1);
        reference_init(&mut again, 3);
        assert_eq!(
            again.params.by_name("conv1.weight").unwrap().data(),
            &get("conv1.weight")[..]
        );
    }
}
