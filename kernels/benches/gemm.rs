//! Our sgemm against `matrixmultiply` (the yardstick), side by side and alternating, on 1024³
//! and on the GEMM shapes of ResNet34's convolutions at 128×171 (per image: M = output
//! channels, K = c_in·kh·kw, N = output pixels). Run:
//!     cargo bench -p lieposenet-kernels --bench gemm
//! Env: BENCH_REPS (default 7) rounds; each round times both engines once per shape and thread
//! count; the figure is the best round (least disturbed by other load on a shared machine).

use lieposenet_kernels::gemm::sgemm;
use lieposenet_kernels::testdata::fill;
use rayon::prelude::*;
use std::hint::black_box;
use std::time::Instant;

/// matrixmultiply on row blocks of C, split over the current rayon pool like ours.
fn mm_sgemm(m: usize, k: usize, n: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    let parts = rayon::current_num_threads();
    let rows = m.div_ceil(parts).max(1);
    c.par_chunks_mut(rows * n).enumerate().for_each(|(t, cb)| {
        let r = cb.len() / n;
        // SAFETY: A's rows t*rows.., B and this block of C are in bounds and disjoint.
        unsafe {
            matrixmultiply::sgemm(
                r,
                k,
                n,
                1.0,
                a[t * rows * k..].as_ptr(),
                k as isize,
                1,
                b.as_ptr(),
                n as isize,
                1,
                0.0,
                cb.as_mut_ptr(),
                n as isize,
                1,
            )
        }
    });
}

fn secs(f: &mut dyn FnMut()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64()
}

fn main() {
    lieposenet_kernels::memory::tune_allocator();
    let reps: usize = std::env::var("BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(7);
    println!(
        "isa {:?}, microkernel {}x{}",
        lieposenet_kernels::micro::active(),
        lieposenet_kernels::micro::Micro::active().mr,
        lieposenet_kernels::micro::Micro::active().nr
    );
    let shapes: [(&str, usize, usize, usize); 7] = [
        ("1024^3", 1024, 1024, 1024),
        ("stem fwd 64x147x5504", 64, 147, 64 * 86),
        ("l1 fwd 64x576x1376", 64, 576, 32 * 43),
        ("l2 fwd 128x1152x352", 128, 1152, 16 * 22),
        ("l3 fwd 256x2304x88", 256, 2304, 8 * 11),
        ("l4 fwd 512x4608x24", 512, 4608, 4 * 6),
        ("l1 bwd-data 576x64x1376", 576, 64, 32 * 43),
    ];
    println!(
        "{:<26} {:>8} {:>8} {:>8} {:>8}   GFLOP/s",
        "M x K x N", "ours 1t", "mm 1t", "ours 2t", "mm 2t"
    );
    for (name, m, k, n) in shapes {
        let a = fill(m * k, 1);
        let b = fill(k * n, 2);
        let mut c = vec![0.0f32; m * n];
        let flops = 2.0 * (m * k * n) as f64;
        // Enough calls per timing for ~20 ms.
        let calls = ((2e-2 * 100e9 / flops) as usize).max(1);
        let mut best = [f64::MAX; 4];
        for _ in 0..reps {
            for (slot, threads) in [(0usize, 1usize), (2, 2)] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| {
                    let mut ours = || {
                        for _ in 0..calls {
                            sgemm(
                                m, k, n, 1.0, &a, k as isize, 1, &b, n as isize, 1, 0.0, &mut c,
                                n as isize, 1,
                            );
                            black_box(&c);
                        }
                    };
                    best[slot] = best[slot].min(secs(&mut ours) / calls as f64);
                    let mut theirs = || {
                        for _ in 0..calls {
                            mm_sgemm(m, k, n, &a, &b, &mut c);
                            black_box(&c);
                        }
                    };
                    best[slot + 1] = best[slot + 1].min(secs(&mut theirs) / calls as f64);
                });
            }
        }
        println!(
            "{:<26} {:>8.1} {:>8.1} {:>8.1} {:>8.1}",
            name,
            flops / best[0] / 1e9,
            flops / best[1] / 1e9,
            flops / best[2] / 1e9,
            flops / best[3] / 1e9
        );
    }
}
