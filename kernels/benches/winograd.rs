//! Winograd F2 / F4 / F2x3 / F4x3 against the direct (implicit-GEMM) kernels on ResNet34's 3×3 stride-1
//! layers, in GFLOP/s-equivalent (direct-convolution FLOPs / time), at 1 and 2 threads.
//! The three methods run round-robin inside one loop, so machine noise hits them alike;
//! figures are medians. Run:
//!     LIEPOSENET_WINOGRAD=off cargo bench -p lieposenet-kernels --bench winograd
//! (`off` makes the "direct" column the direct kernel; otherwise it is the automatic choice).
//! Env: BENCH_BATCH (default 32), BENCH_REPS (default 7), BENCH_THREADS (default "1,2"),
//! BENCH_INPUT ("128x171", "64x85" or "both", the default), BENCH_LAYERS (e.g. "1,4"; default
//! all), BENCH_PASSES (e.g. "fwd,bwd-w"; default all), BENCH_PREPARED=1 (forward from weights
//! transformed once, as inference runs it), BENCH_TILES (e.g. "F4" or "direct,F4": only those
//! columns run, the others print "-", so a profile shows one method alone).

use lieposenet_kernels::testdata::{
    conv3x3, conv_inputs, RESNET34_3X3_128X171, RESNET34_3X3_64X85,
};
use lieposenet_kernels::winograd::{self, Pass, Tile};
use lieposenet_kernels::{conv2d_backward_data, conv2d_backward_weight, conv2d_forward};
use std::hint::black_box;
use std::time::Instant;

/// Channels, height, width of one 3×3/1 layer's input.
type Layer = (usize, usize, usize);

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// Median seconds of each closure, run round-robin `reps` times after one warm-up each.
fn time_round_robin(reps: usize, fs: &mut [&mut dyn FnMut()]) -> Vec<f64> {
    for f in fs.iter_mut() {
        f();
    }
    let mut t = vec![Vec::new(); fs.len()];
    for _ in 0..reps {
        for (i, f) in fs.iter_mut().enumerate() {
            let s = Instant::now();
            f();
            t[i].push(s.elapsed().as_secs_f64());
        }
    }
    t.into_iter()
        .map(|mut v| {
            v.sort_by(|a, b| a.partial_cmp(b).unwrap());
            v[v.len() / 2]
        })
        .collect()
}

fn main() {
    lieposenet_kernels::memory::tune_allocator();
    let batch: usize = env("BENCH_BATCH", 32);
    let reps: usize = env("BENCH_REPS", 7);
    let threads: String = env("BENCH_THREADS", "1,2".to_string());
    let input: String = env("BENCH_INPUT", "both".to_string());
    let mut planes: Vec<(&str, [Layer; 4])> = Vec::new();
    if input == "both" || input == "128x171" {
        planes.push(("128x171", RESNET34_3X3_128X171));
    }
    if input == "both" || input == "64x85" {
        planes.push(("64x85", RESNET34_3X3_64X85));
    }
    println!(
        "isa {:?}, batch {batch}, reps {reps}",
        lieposenet_kernels::micro::active()
    );
    for nt in threads
        .split(',')
        .filter_map(|s| s.trim().parse::<usize>().ok())
    {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(nt)
            .build()
            .unwrap();
        pool.install(|| {
            for (name, layers) in &planes {
                println!(
                    "\n{nt} thread(s), input {name}: GFLOP/s-equivalent (direct FLOPs / time)"
                );
                println!(
                    "{:<18} {:<6} {:>8} {:>8} {:>8} {:>8} {:>8}  choose",
                    "layer", "pass", "direct", "F2", "F4", "F2x3", "F4x3"
                );
                let only: String = env("BENCH_LAYERS", String::new());
                for (li, &(c, h, w)) in layers.iter().enumerate() {
                    if !only.is_empty()
                        && !only.split(',').any(|s| s.trim() == (li + 1).to_string())
                    {
                        continue;
                    }
                    bench_layer(batch, reps, li + 1, c, h, w);
                }
            }
        });
    }
}

fn bench_layer(batch: usize, reps: usize, layer: usize, c: usize, h: usize, w: usize) {
    let g = conv3x3(batch, c, (h, w), c, (1, 1));
    let [x, wt, dy] = conv_inputs(&g);
    const N: usize = 1 + Tile::ALL.len();
    // One output buffer per method, so the closures borrow disjoint buffers.
    let mut ys: [Vec<f32>; N] = std::array::from_fn(|_| vec![0.0f32; g.y_len()]);
    let mut dxs: [Vec<f32>; N] = std::array::from_fn(|_| vec![0.0f32; g.x_len()]);
    let mut dws: [Vec<f32>; N] = std::array::from_fn(|_| vec![0.0f32; g.w_len()]);
    let f = g.flops();
    let passes: String = env("BENCH_PASSES", "fwd,bwd-d,bwd-w".to_string());
    let prepared = env("BENCH_PREPARED", 0u8) == 1;
    for pass in [Pass::Forward, Pass::BackwardData, Pass::BackwardWeight] {
        if !passes.split(',').any(|s| s.trim() == pass_name(pass)) {
            continue;
        }
        let (x, wt, dy, g) = (&x, &wt, &dy, &g);
        let mut fs: Vec<Box<dyn FnMut() + '_>> = Vec::new();
        match pass {
            Pass::Forward if prepared => {
                // Inference: weights transformed once (BN scale 1), outside the timing.
                let micro = lieposenet_kernels::micro::Micro::active();
                let ones = vec![1.0f32; g.c_out];
                for (i, y) in ys.iter_mut().enumerate() {
                    let u = (i > 0).then(|| {
                        let plan = winograd::Plan::new(micro, g, Tile::ALL[i - 1]);
                        (plan, plan.prepare_forward_scaled(wt, &ones))
                    });
                    fs.push(Box::new(move || match &u {
                        None => conv2d_forward(g, x, wt, black_box(y)),
                        Some((plan, u)) => plan.forward_prepared(u, x, black_box(y)),
                    }));
                }
            }
            Pass::Forward => {
                for (i, y) in ys.iter_mut().enumerate() {
                    fs.push(Box::new(move || match i {
                        0 => conv2d_forward(g, x, wt, black_box(y)),
                        _ => winograd::forward(g, Tile::ALL[i - 1], x, wt, black_box(y)),
                    }));
                }
            }
            Pass::BackwardData => {
                for (i, dx) in dxs.iter_mut().enumerate() {
                    fs.push(Box::new(move || match i {
                        0 => conv2d_backward_data(g, dy, wt, black_box(dx)),
                        _ => winograd::backward_data(g, Tile::ALL[i - 1], dy, wt, black_box(dx)),
                    }));
                }
            }
            Pass::BackwardWeight => {
                for (i, dw) in dws.iter_mut().enumerate() {
                    fs.push(Box::new(move || match i {
                        0 => conv2d_backward_weight(g, x, dy, black_box(dw)),
                        _ => winograd::backward_weight(g, Tile::ALL[i - 1], x, dy, black_box(dw)),
                    }));
                }
            }
            // Timed as `Forward if prepared` (BENCH_PREPARED=1).
            Pass::Inference => unreachable!("not in the pass list"),
        }
        let tiles: String = env("BENCH_TILES", String::new());
        let names = ["direct", "F2", "F4", "F2x3", "F4x3"];
        let on: Vec<bool> = names
            .iter()
            .map(|n| tiles.is_empty() || tiles.split(',').any(|s| s.trim() == *n))
            .collect();
        let mut refs: Vec<&mut dyn FnMut()> = fs
            .iter_mut()
            .zip(&on)
            .filter(|(_, &o)| o)
            .map(|(f, _)| &mut **f as _)
            .collect();
        let mut t = time_round_robin(reps, &mut refs).into_iter();
        let gf: Vec<String> = on
            .iter()
            .map(|&o| match o {
                true => format!("{:.1}", f / t.next().unwrap() / 1e9),
                false => "-".to_string(),
            })
            .collect();
        println!(
            "l{layer} {c:>3}ch {h:>2}x{w:<3}   {:<6} {:>8} {:>8} {:>8} {:>8} {:>8}  {:?}",
            pass_name(pass),
            gf[0],
            gf[1],
            gf[2],
            gf[3],
            gf[4],
            match pass {
                Pass::Forward if prepared => winograd::choose(g, Pass::Inference),
                _ => winograd::choose(g, pass),
            }
        );
    }
}

fn pass_name(p: Pass) -> &'static str {
    match p {
        Pass::Forward => "fwd",
        Pass::BackwardData => "bwd-d",
        Pass::BackwardWeight => "bwd-w",
        Pass::Inference => "infer",
    }
}
