//! Conv kernel throughput on every distinct ResNet34 conv shape at a 128×171 input, and
//! sgemm 1024³ as the machine's ceiling. Run:
//!     cargo bench -p lieposenet-kernels --bench conv
//! Env: BENCH_BATCH (default 32), BENCH_SECS per kernel (default 0.3), RAYON_NUM_THREADS,
//! LIEPOSENET_ISA, BENCH_INPUT ("H W", default "128 171"), BENCH_ONLY (run only the shapes whose name contains it) and BENCH_PASS
//! (`fwd`, `bwd-data` or `bwd-wt`: time only that pass, e.g. under a profiler). Times are the best call of each kernel (the least disturbed one on a
//! shared machine); compare engines only side by side in one run of one script.
//! Its PyTorch counterpart is benches/torch_conv.py at the repo root (same shapes, order).

use lieposenet_kernels::gemm::{sgemm, Gemm, MatMut, MatRef};
use lieposenet_kernels::testdata::{conv_inputs, conv_square, fill};
use lieposenet_kernels::{conv2d_backward_data, conv2d_backward_weight, conv2d_forward};
use std::hint::black_box;
use std::time::Instant;

/// One square-kernel conv layer shape (the batch is chosen at run time).
#[derive(Clone, Copy)]
struct Shape {
    name: &'static str,
    c_in: usize,
    h: usize,
    w: usize,
    c_out: usize,
    k: usize,
    s: usize,
    p: usize,
}

const fn sh(
    name: &'static str,
    c_in: usize,
    hw: (usize, usize),
    c_out: usize,
    ksp: (usize, usize, usize),
) -> Shape {
    Shape {
        name,
        c_in,
        h: hw.0,
        w: hw.1,
        c_out,
        k: ksp.0,
        s: ksp.1,
        p: ksp.2,
    }
}

/// Every distinct ResNet34 conv at a 128×171 input, in network order.
const SHAPES: [Shape; 11] = [
    sh("stem 7x7/2 3->64", 3, (128, 171), 64, (7, 2, 3)),
    sh("l1 3x3/1 64", 64, (32, 43), 64, (3, 1, 1)),
    sh("l2 3x3/2 64->128", 64, (32, 43), 128, (3, 2, 1)),
    sh("l2 ds 1x1/2 64->128", 64, (32, 43), 128, (1, 2, 0)),
    sh("l2 3x3/1 128", 128, (16, 22), 128, (3, 1, 1)),
    sh("l3 3x3/2 128->256", 128, (16, 22), 256, (3, 2, 1)),
    sh("l3 ds 1x1/2 128->256", 128, (16, 22), 256, (1, 2, 0)),
    sh("l3 3x3/1 256", 256, (8, 11), 256, (3, 1, 1)),
    sh("l4 3x3/2 256->512", 256, (8, 11), 512, (3, 2, 1)),
    sh("l4 ds 1x1/2 256->512", 256, (8, 11), 512, (1, 2, 0)),
    sh("l4 3x3/1 512", 512, (4, 6), 512, (3, 1, 1)),
];

/// Best seconds per call of `f`, after one warm-up, over at least 3 calls and `secs`.
fn time(secs: f64, mut f: impl FnMut()) -> f64 {
    f();
    let mut v = Vec::new();
    let start = Instant::now();
    while v.len() < 3 || start.elapsed().as_secs_f64() < secs {
        let t = Instant::now();
        f();
        v.push(t.elapsed().as_secs_f64());
    }
    v.iter().cloned().fold(f64::MAX, f64::min)
}

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    lieposenet_kernels::memory::tune_allocator();
    let batch: usize = env("BENCH_BATCH", 32);
    let secs: f64 = env("BENCH_SECS", 0.3);
    println!(
        "rayon threads: {}, batch {batch}, input {}",
        rayon::current_num_threads(),
        env("BENCH_INPUT", "128x171".to_string())
    );

    let nn = 1024;
    let a = fill(nn * nn, 1);
    let b = fill(nn * nn, 2);
    let mut c = vec![0.0f32; nn * nn];
    let flops = 2.0 * (nn * nn * nn) as f64;
    let ld = nn as isize;
    let t_par = time(secs, || {
        sgemm(nn, nn, nn, 1.0, &a, ld, 1, &b, ld, 1, 0.0, &mut c, ld, 1);
        black_box(&c);
    });
    let t_ser = time(secs, || {
        let (a, b) = (MatRef::new(&a, ld, 1), MatRef::new(&b, ld, 1));
        let product = Gemm {
            m: nn,
            k: nn,
            n: nn,
            alpha: 1.0,
            a,
            b,
            beta: 0.0,
        };
        product.run_serial(MatMut::new(&mut c, ld, 1));
        black_box(&c);
    });
    println!(
        "sgemm 1024^3: {:.1} GFLOP/s (rayon split), {:.1} GFLOP/s (one thread)",
        flops / t_par / 1e9,
        flops / t_ser / 1e9
    );

    println!(
        "{:<22} {:>7} {:>9} {:>9} {:>9}",
        "shape", "GFLOP", "fwd", "bwd-data", "bwd-wt"
    );
    let mut total = [0.0f64; 3];
    let mut total_flops = 0.0;
    let only: String = env("BENCH_ONLY", String::new());
    let pass: String = env("BENCH_PASS", String::new());
    // BENCH_INPUT="H W": the same layers at another input size (each stride-2 stage maps a
    // side h to (h - 1) / 2 + 1, as ResNet34's convolutions and max-pool do).
    let input: Vec<usize> = env("BENCH_INPUT", "128 171".to_string())
        .split_whitespace()
        .filter_map(|v| v.parse().ok())
        .collect();
    assert_eq!(input.len(), 2, "BENCH_INPUT: expected \"H W\"");
    let half = |v: usize| (v - 1) / 2 + 1;
    let side = |base: usize, v: usize| {
        // Stage of a 128x171 side: 128 -> 0, 32 -> 2, 16 -> 3, 8 -> 4, 4 -> 5.
        let stage = [128usize, 64, 32, 16, 8, 4]
            .iter()
            .position(|&b| b == base)
            .unwrap();
        (0..stage).fold(v, |x, _| half(x))
    };
    for sp0 in SHAPES.iter().filter(|s| s.name.contains(only.as_str())) {
        let sp = &Shape {
            h: side(sp0.h, input[0]),
            w: if sp0.w == 171 {
                input[1]
            } else {
                side(sp0.h, input[1])
            },
            ..*sp0
        };
        let g = conv_square(batch, sp.c_in, (sp.h, sp.w), sp.c_out, (sp.k, sp.s, sp.p));
        let [x, wt, dy] = conv_inputs(&g);
        let mut y = vec![0.0; g.y_len()];
        let mut dx = vec![0.0; g.x_len()];
        let mut dw = vec![0.0; g.w_len()];
        // A pass left out by BENCH_PASS shows as infinite time (0 GFLOP/s).
        let on = |name: &str| pass.is_empty() || pass == name;
        let t = [
            if on("fwd") {
                time(secs, || conv2d_forward(&g, &x, &wt, black_box(&mut y)))
            } else {
                f64::INFINITY
            },
            if on("bwd-data") {
                time(secs, || {
                    conv2d_backward_data(&g, &dy, &wt, black_box(&mut dx))
                })
            } else {
                f64::INFINITY
            },
            if on("bwd-wt") {
                time(secs, || {
                    conv2d_backward_weight(&g, &x, &dy, black_box(&mut dw))
                })
            } else {
                f64::INFINITY
            },
        ];
        let f = g.flops();
        total_flops += f;
        for i in 0..3 {
            total[i] += t[i];
        }
        println!(
            "{:<22} {:>7.3} {:>9.1} {:>9.1} {:>9.1}   GFLOP/s",
            sp.name,
            f / 1e9,
            f / t[0] / 1e9,
            f / t[1] / 1e9,
            f / t[2] / 1e9
        );
    }
    println!(
        "{:<22} {:>7.3} {:>9.1} {:>9.1} {:>9.1}   GFLOP/s (sum of flops / sum of times)",
        "all shapes",
        total_flops / 1e9,
        total_flops / total[0] / 1e9,
        total_flops / total[1] / 1e9,
        total_flops / total[2] / 1e9
    );
}
