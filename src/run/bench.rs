//! `lieposenet bench`: training-step and inference throughput of PoseNet on random input, with
//! the counted convolution work, so it can be read beside `benches/torch_step.py`.

use super::error::{Result, RunError};
use crate::autodiff::Tape;
use crate::model::{PoseNet, PoseNetConfig};
use crate::ops::Mode;
use crate::optim::Adam;
use crate::tensor::Tensor;
use lieposenet_kernels::Conv2dGeom;
use std::time::Instant;

#[derive(clap::Args, Clone, Debug)]
pub struct BenchArgs {
    /// Input height and width.
    #[arg(long, num_args = 2, default_values_t = [64, 85])]
    pub size: Vec<usize>,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    #[arg(long, value_enum, default_value_t = crate::model::Arch::ResNet34)]
    pub arch: crate::model::Arch,
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    #[arg(long, default_value_t = 2048)]
    pub hidden: usize,
    #[arg(long, default_value_t = 28)]
    pub outputs: usize,
    #[arg(long)]
    pub threads: Option<usize>,
    /// Arithmetic of the convolutions (see `train --precision`).
    #[arg(long, value_enum, default_value_t = super::precision::Precision::Fp32)]
    pub precision: super::precision::Precision,
    /// Per-layer breakdown instead: time forward, backward-data and backward-weight of every
    /// distinct convolution of the network at this size and batch (JSON lines).
    #[arg(long)]
    pub layers: bool,
    /// Time one real training epoch instead: loader, image decode, resize, train steps over
    /// the training split of the scenes in --data.
    #[arg(long)]
    pub epoch: bool,
    /// Data folder for --epoch (any layout `train --data` reads).
    #[arg(long)]
    pub data: Option<std::path::PathBuf>,
    /// The layout of --data (default: recognised from each scene folder).
    #[arg(long)]
    pub format: Option<crate::data::DataFormat>,
    /// COLMAP scenes without a test.txt: every Nth image by name is a test image.
    #[arg(long, default_value_t = crate::data::layout::DEFAULT_TEST_EVERY)]
    pub test_every: usize,
    /// With --epoch: stop after this many steps and extrapolate to the whole epoch.
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// With --epoch: shorter image side after resizing.
    #[arg(long, default_value_t = 256)]
    pub resize: usize,
}

/// Multiply-accumulates of one image's forward pass through the convolutions and linear layers.
pub(crate) fn forward_macs(net: &PoseNet, h: usize, w: usize) -> f64 {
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
pub(crate) fn peak_rss_mb() -> Option<f64> {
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
            .map_err(RunError::Threads)?;
    }
    super::precision::apply(a.precision)?;
    // On a pool worker, as the commands run (see `pool`).
    crate::pool::run(|| {
        if a.layers {
            run_layers(a)
        } else if a.epoch {
            run_epoch(a)
        } else {
            run_steps(a)
        }
    })
}

impl BenchArgs {
    /// The benchmarked network: seed 0, the asked architecture, head and outputs.
    fn network(&self) -> Result<PoseNet> {
        let cfg = PoseNetConfig {
            arch: self.arch,
            hidden: self.hidden,
            outputs: self.outputs,
            ..Default::default()
        };
        PoseNet::new(&cfg, 0).map_err(RunError::Network)
    }
}

fn run_steps(a: &BenchArgs) -> Result<()> {
    let (h, w) = (a.size[0], a.size[1]);
    let mut net = a.network()?;
    let mut adam = Adam::default();
    let x: Vec<f32> = (0..a.batch * 3 * h * w)
        .map(|i| ((i * 2654435761) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    let k = a.outputs;
    // Seconds spent in forward, backward and the optimiser over the timed steps.
    let mut phases = [0.0f64; 3];
    let mut train_step = |net: &mut PoseNet, phases: &mut [f64; 3]| {
        let t = Instant::now();
        let mut tape = Tape::new();
        let xv = tape.input(Tensor::from_vec(&[a.batch, 3, h, w], x.clone()));
        let out = net.forward(&mut tape, xv, Mode::Train, 0);
        phases[0] += t.elapsed().as_secs_f64();
        let t = Instant::now();
        // MSE against zeros, as the PyTorch counterpart does.
        let n = (a.batch * k) as f32;
        let g: Vec<f32> = tape
            .value(&out)
            .data()
            .iter()
            .map(|v| 2.0 * v / n)
            .collect();
        let grads = tape.backward(out, Tensor::from_vec(&[a.batch, k], g), &net.params);
        {
            let _t = crate::profile::scope("free the tape");
            drop(tape);
        }
        phases[1] += t.elapsed().as_secs_f64();
        let t = Instant::now();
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
        drop(grads);
        phases[2] += t.elapsed().as_secs_f64();
    };
    // Two warm-up steps, as in the PyTorch script.
    for _ in 0..2 {
        train_step(&mut net, &mut [0.0; 3]);
    }
    crate::profile::reset();
    let t0 = Instant::now();
    for _ in 0..a.steps {
        train_step(&mut net, &mut phases);
    }
    let profile = crate::profile::take();
    let train_s = t0.elapsed().as_secs_f64() / a.steps as f64;
    let img = Tensor::from_vec(&[a.batch, 3, h, w], x.clone());
    net.predict(img.clone());
    crate::profile::reset();
    let t0 = Instant::now();
    for _ in 0..a.steps {
        net.predict(img.clone());
    }
    let infer_s = t0.elapsed().as_secs_f64() / a.steps as f64;
    let infer_profile = crate::profile::take();
    let macs = forward_macs(&net, h, w);
    let j = serde_json::json!({
        "engine": "lieposenet",
        "precision": super::precision::describe(a.precision),
        "arch": a.arch, "size": [h, w], "batch": a.batch, "threads": rayon::current_num_threads(),
        "train_img_s": a.batch as f64 / train_s,
        "infer_img_s": a.batch as f64 / infer_s,
        "forward_gmac_per_img": macs / 1e9,
        // A training step is ≈ 3 forward passes of work (forward, backward-data, backward-weight).
        "train_gflop_s": 3.0 * 2.0 * macs * a.batch as f64 / train_s / 1e9,
        "infer_gflop_s": 2.0 * macs * a.batch as f64 / infer_s / 1e9,
        "peak_rss_mb": peak_rss_mb(),
        "train_profile_s": profile
            .iter()
            .map(|(name, s, calls)| serde_json::json!({"op": name, "s_per_step": s / a.steps as f64, "calls_per_step": *calls as f64 / a.steps as f64}))
            .collect::<Vec<_>>(),
        "infer_profile_s": infer_profile
            .iter()
            .map(|(name, s, calls)| serde_json::json!({"op": name, "s_per_step": s / a.steps as f64, "calls_per_step": *calls as f64 / a.steps as f64}))
            .collect::<Vec<_>>(),
        "train_phase_s": {
            "forward": phases[0] / a.steps as f64,
            "backward": phases[1] / a.steps as f64,
            "optimiser": phases[2] / a.steps as f64,
        },
    });
    println!("{j}");
    Ok(())
}

/// Every convolution of the backbone at input `h × w`, in network order, as
/// (layer name, geometry); `n` is the batch.
pub(crate) fn conv_geometries(
    net: &PoseNet,
    n: usize,
    h: usize,
    w: usize,
) -> Vec<(String, Conv2dGeom)> {
    let p = &net.params;
    let mut out = Vec::new();
    let mut add = |name: &str, wid, cfg: crate::ops::conv2d::ConvCfg, h: usize, w: usize| {
        let g = crate::ops::conv2d::geometry(
            &[n, p.get(wid).shape()[1], h, w],
            p.get(wid).shape(),
            cfg,
        );
        out.push((name.to_string(), g));
        (g.out_h(), g.out_w())
    };
    let bb = &net.backbone;
    let (mut h, mut w) = add("conv1", bb.conv1.weight, bb.conv1.cfg, h, w);
    h = (h + 2 - 3) / 2 + 1;
    w = (w + 2 - 3) / 2 + 1;
    for (si, stage) in bb.stages.iter().enumerate() {
        for (bi, blk) in stage.iter().enumerate() {
            let pre = format!("layer{}.{bi}", si + 1);
            let (oh, ow) = add(
                &format!("{pre}.conv1"),
                blk.conv1.weight,
                blk.conv1.cfg,
                h,
                w,
            );
            add(
                &format!("{pre}.conv2"),
                blk.conv2.weight,
                blk.conv2.cfg,
                oh,
                ow,
            );
            if let Some((c, _)) = &blk.downsample {
                add(&format!("{pre}.downsample.0"), c.weight, c.cfg, h, w);
            }
            h = oh;
            w = ow;
        }
    }
    out
}

/// Median seconds of `f` over at least `reps` calls after one warm-up call.
fn median_secs(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut v: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn describe(g: &Conv2dGeom) -> String {
    format!(
        "{}x{}/{} {}->{} at {}x{}",
        g.kh, g.kw, g.sh, g.c_in, g.c_out, g.h, g.w
    )
}

/// `bench --layers`: one JSON line per distinct convolution geometry (with how many layers
/// share it), times in milliseconds per call for the whole batch.
fn run_layers(a: &BenchArgs) -> Result<()> {
    let (h, w) = (a.size[0], a.size[1]);
    let net = a.network()?;
    let mut distinct: Vec<(Vec<String>, Conv2dGeom)> = Vec::new();
    for (name, g) in conv_geometries(&net, a.batch, h, w) {
        match distinct.iter_mut().find(|(_, d)| *d == g) {
            Some((names, _)) => names.push(name),
            None => distinct.push((vec![name], g)),
        }
    }
    let fill = |len: usize, seed: usize| -> Vec<f32> {
        (0..len)
            .map(|i| (((i + seed) * 2654435761) % 1000) as f32 / 500.0 - 1.0)
            .collect()
    };
    for (names, g) in &distinct {
        let x = fill(g.x_len(), 1);
        let wt = fill(g.w_len(), 2);
        let dy = fill(g.y_len(), 3);
        let mut y = vec![0.0f32; g.y_len()];
        let mut dx = vec![0.0f32; g.x_len()];
        let mut dw = vec![0.0f32; g.w_len()];
        let reps = a.steps.max(3);
        let fwd = median_secs(reps, || {
            lieposenet_kernels::conv2d_forward(g, &x, &wt, &mut y)
        });
        // The stem's input is the image: training never asks for its gradient.
        let bwd_data = (g.c_in != 3).then(|| {
            median_secs(reps, || {
                lieposenet_kernels::conv2d_backward_data(g, &dy, &wt, &mut dx)
            })
        });
        let bwd_w = median_secs(reps, || {
            lieposenet_kernels::conv2d_backward_weight(g, &x, &dy, &mut dw)
        });
        let j = serde_json::json!({
            "layers": names, "count": names.len(), "shape": describe(g),
            "n": g.n, "c_in": g.c_in, "h": g.h, "w": g.w, "c_out": g.c_out,
            "k": g.kh, "stride": g.sh, "pad": g.ph,
            "gflop": g.flops() / 1e9,
            "fwd_ms": fwd * 1e3,
            "bwd_data_ms": bwd_data.map(|t| t * 1e3),
            "bwd_weight_ms": bwd_w * 1e3,
            "threads": rayon::current_num_threads(),
            "algo": lieposenet_kernels::conv_algorithm(g),
        });
        println!("{j}");
    }
    Ok(())
}

/// `bench --epoch`: one real training epoch (loader with PNG decode and resize, train steps,
/// no evaluation) over the training split in --data; one JSON line.
fn run_epoch(a: &BenchArgs) -> Result<()> {
    let data = a.data.clone().ok_or(RunError::BenchNeedsData)?;
    let out = std::env::temp_dir().join(format!("lieposenet-bench-epoch-{}", std::process::id()));
    let cfg = crate::run::TrainConfig {
        data,
        format: a.format,
        test_every: a.test_every,
        loss: crate::loss::LossKind::PoseNet,
        arch: a.arch,
        hidden: a.hidden,
        epochs: 1,
        batch: a.batch,
        size: a.resize,
        // PNG decode and resize inside the timed epoch, as PyTorch's DataLoader does them.
        stream: true,
        out: out.clone(),
        ..Default::default()
    };
    let mut tr = crate::run::Trainer::new(cfg, false)?;
    let frames = tr.train.len();
    let steps_total = tr.train.num_batches();
    let limit = a.max_steps.unwrap_or(usize::MAX).min(steps_total);
    let t0 = Instant::now();
    let mut images = 0usize;
    let mut it = tr.train.epoch(0);
    for step in 0..limit {
        let Some(b) = it.next() else { break };
        let b = b?;
        images += b.n;
        tr.step(b, 1e-4, step as u64)?;
    }
    let secs = t0.elapsed().as_secs_f64();
    drop(it);
    let _ = std::fs::remove_dir_all(&out);
    let img_s = images as f64 / secs;
    let j = serde_json::json!({
        "engine": "lieposenet", "frames": frames, "timed_images": images,
        "batch": a.batch, "resize": a.resize, "threads": rayon::current_num_threads(),
        "seconds": secs, "img_s": img_s,
        "epoch_minutes": frames as f64 / img_s / 60.0,
        "extrapolated": images < frames,
        "peak_rss_mb": peak_rss_mb(),
    });
    println!("{j}");
    Ok(())
}
