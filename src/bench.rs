//! `lieposenet bench`: training-step and inference throughput of PoseNet on random input, with
//! the counted convolution work, so it can be read beside `benches/torch_step.py`.

use crate::autodiff::Tape;
use crate::model::{PoseNet, PoseNetConfig};
use crate::ops::Mode;
use crate::optim::Adam;
use crate::tensor::Tensor;
use anyhow::{anyhow, Result};
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct BenchArgs {
    /// Input height and width.
    #[arg(long, num_args = 2, default_values_t = [64, 85])]
    pub size: Vec<usize>,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    #[arg(long, default_value = "resnet34")]
    pub arch: String,
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    #[arg(long, default_value_t = 2048)]
    pub hidden: usize,
    #[arg(long, default_value_t = 28)]
    pub outputs: usize,
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Multiply-accumulates of one image's forward pass through the convolutions and linear layers.
pub fn forward_macs(net: &PoseNet, h: usize, w: usize) -> f64 {
    let conv = |c_in: usize, c_out: usize, k: usize, s: usize, p: usize, h: usize, w: usize| {
        let oh = (h + 2 * p - k) / s + 1;
        let ow = (w + 2 * p - k) / s + 1;
        ((c_in * c_out * k * k * oh * ow) as f64, oh, ow)
    };
    let (mut macs, mut h, mut w) = conv(3, 64, 7, 2, 3, h, w);
    h = (h + 2 - 3) / 2 + 1;
    w = (w + 2 - 3) / 2 + 1;
    for stage in &net.backbone.stages {
        for blk in stage {
            let s1 = net.params.get(blk.conv1.weight).shape().to_vec();
            let (m1, oh, ow) = conv(s1[1], s1[0], 3, blk.conv1.cfg.stride.0, 1, h, w);
            let (m2, _, _) = conv(s1[0], s1[0], 3, 1, 1, oh, ow);
            macs += m1 + m2;
            if blk.downsample.is_some() {
                macs += conv(s1[1], s1[0], 1, blk.conv1.cfg.stride.0, 0, h, w).0;
            }
            h = oh;
            w = ow;
        }
    }
    let hidden = net.cfg.hidden;
    macs += if hidden > 0 {
        (512 * hidden + hidden * net.cfg.outputs) as f64
    } else {
        (512 * net.cfg.outputs) as f64
    };
    macs
}

/// Peak resident memory of this process, from /proc (Linux), in MB.
pub fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

pub fn run(a: &BenchArgs) -> Result<()> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .map_err(|e| anyhow!("threads: {e}"))?;
    }
    let (h, w) = (a.size[0], a.size[1]);
    let cfg = PoseNetConfig {
        arch: a.arch.clone(),
        hidden: a.hidden,
        outputs: a.outputs,
        ..Default::default()
    };
    let mut net = PoseNet::new(&cfg, 0).map_err(|e| anyhow!(e))?;
    let mut adam = Adam::default();
    let x: Vec<f32> = (0..a.batch * 3 * h * w)
        .map(|i| ((i * 2654435761) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    let k = a.outputs;
    let mut train_step = |net: &mut PoseNet| {
        let mut tape = Tape::new();
        let xv = tape.input(Tensor::from_vec(&[a.batch, 3, h, w], x.clone()));
        let out = net.forward(&mut tape, xv, Mode::Train, 0);
        // MSE against zeros, as the PyTorch counterpart does.
        let n = (a.batch * k) as f32;
        let g: Vec<f32> = tape
            .value(&out)
            .data()
            .iter()
            .map(|v| 2.0 * v / n)
            .collect();
        let grads = tape.backward(out, Tensor::from_vec(&[a.batch, k], g), &net.params);
        adam.begin_step();
        let ids: Vec<_> = net
            .params
            .iter()
            .filter(|(_, p)| p.trainable)
            .map(|(i, _)| i)
            .collect();
        for id in ids {
            let name = net.params.param(id).name.clone();
            let gd = grads.get(id).expect("gradient");
            adam.update(
                &name,
                net.params.get_mut(id).data_mut(),
                gd.data(),
                1e-4,
                5e-4,
            );
        }
    };
    // Two warm-up steps, as in the PyTorch script.
    for _ in 0..2 {
        train_step(&mut net);
    }
    let t0 = Instant::now();
    for _ in 0..a.steps {
        train_step(&mut net);
    }
    let train_s = t0.elapsed().as_secs_f64() / a.steps as f64;
    let img = Tensor::from_vec(&[a.batch, 3, h, w], x.clone());
    net.predict(img.clone());
    let t0 = Instant::now();
    for _ in 0..a.steps {
        net.predict(img.clone());
    }
    let infer_s = t0.elapsed().as_secs_f64() / a.steps as f64;
    let macs = forward_macs(&net, h, w);
    let j = serde_json::json!({
        "engine": "lieposenet",
        "arch": a.arch, "size": [h, w], "batch": a.batch, "threads": rayon::current_num_threads(),
        "train_img_s": a.batch as f64 / train_s,
        "infer_img_s": a.batch as f64 / infer_s,
        "forward_gmac_per_img": macs / 1e9,
        // A training step is ≈ 3 forward passes of work (forward, backward-data, backward-weight).
        "train_gflop_s": 3.0 * 2.0 * macs * a.batch as f64 / train_s / 1e9,
        "infer_gflop_s": 2.0 * macs * a.batch as f64 / infer_s / 1e9,
        "peak_rss_mb": peak_rss_mb(),
    });
    println!("{j}");
    Ok(())
}
