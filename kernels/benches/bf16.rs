//! One thread: `gemm_bf16` (packing included, on its active path) beside our fp32 sgemm on
//! a few ResNet34 conv GEMM shapes at 128×171 (M = output channels, K = c_in·kh·kw, N =
//! output pixels). Run:
//!     cargo bench -p lieposenet-kernels --bench bf16
//! Env: BENCH_REPS (default 5) rounds; the figure is the best round.

use lieposenet_kernels::bf16::{bf16_path, f32_slice_to_bf16, gemm_bf16};
use lieposenet_kernels::gemm::sgemm;
use lieposenet_kernels::testdata::fill;
use std::hint::black_box;
use std::time::Instant;

fn best_secs(reps: usize, calls: usize, f: &mut dyn FnMut()) -> f64 {
    let mut best = f64::MAX;
    for _ in 0..reps {
        let t = Instant::now();
        for _ in 0..calls {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / calls as f64);
    }
    best
}

fn to_bf16(x: &[f32]) -> Vec<u16> {
    let mut out = vec![0u16; x.len()];
    f32_slice_to_bf16(x, &mut out);
    out
}

fn main() {
    lieposenet_kernels::memory::tune_allocator();
    let reps: usize = std::env::var("BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    println!(
        "bf16 path {}, fp32 isa {:?}, 1 thread",
        bf16_path().name(),
        lieposenet_kernels::micro::active()
    );
    let shapes: [(&str, usize, usize, usize); 4] = [
        ("l1 fwd 64x576x1376", 64, 576, 32 * 43),
        ("l2 fwd 128x1152x352", 128, 1152, 16 * 22),
        ("l3 fwd 256x2304x88", 256, 2304, 8 * 11),
        ("l4 fwd 512x4608x24", 512, 4608, 4 * 6),
    ];
    println!("{:<24} {:>9} {:>9}   GFLOP/s", "M x K x N", "bf16", "fp32");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool.install(|| {
        for (name, m, k, n) in shapes {
            let (a, b) = (fill(m * k, 1), fill(k * n, 2));
            let (ah, bh) = (to_bf16(&a), to_bf16(&b));
            let mut c = vec![0.0f32; m * n];
            let flops = 2.0 * (m * k * n) as f64;
            let calls = ((2e-2 * 50e9 / flops) as usize).max(1);
            let t16 = best_secs(reps, calls, &mut || {
                gemm_bf16(m, n, k, &ah, &bh, &mut c, false);
                black_box(&c);
            });
            let t32 = best_secs(reps, calls, &mut || {
                let (rk, rn) = (k as isize, n as isize);
                sgemm(m, k, n, 1.0, &a, rk, 1, &b, rn, 1, 0.0, &mut c, rn, 1);
                black_box(&c);
            });
            println!(
                "{name:<24} {:>9.1} {:>9.1}",
                flops / t16 / 1e9,
                flops / t32 / 1e9
            );
        }
    });
}
