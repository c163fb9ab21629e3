//! The forward and backward-data Winograd transforms on 16 tiles at once, and backward-weight's
//! input transforms on 16 channels at once (the AVX-512 path's default), against the 8-lane
//! build, on ResNet34's Winograd layers: both run in one process,
//! alternated call by call, so the host's drifts in speed hit them alike; each line is the
//! median time of each and the median and quartiles of the per-pair ratios. Run:
//!     cargo bench -p lieposenet-kernels --bench winograd_lanes
//! Env: BENCH_BATCH (default 32), BENCH_PAIRS (default 20), RAYON_NUM_THREADS (1 for one core).
//! On a CPU without AVX-512 (VL, DQ) both columns are the 8-tile build.

use lieposenet_kernels::testdata::{conv3x3, conv_inputs};
use lieposenet_kernels::winograd::{self, force_narrow_transforms, Tile};
use std::time::Instant;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    lieposenet_kernels::memory::tune_allocator();
    let (n, pairs) = (env("BENCH_BATCH", 32), env("BENCH_PAIRS", 20));
    println!(
        "isa {:?}, batch {n}, {pairs} pairs, {} thread(s)",
        lieposenet_kernels::micro::Micro::active().isa,
        rayon::current_num_threads()
    );
    println!(
        "| layer | tile | pass | 8 lanes ms | 16 lanes ms | ratio, median of pairs [quartiles] |"
    );
    println!("|---|---|---|---|---|---|");
    // (channels, height, width, tile): the choices of `winograd::choose` at 128×171 and 64×85.
    for (c, h, w, tile) in [
        (64, 32, 43, Tile::F4),
        (128, 16, 22, Tile::F4),
        (256, 8, 11, Tile::F4),
        (512, 4, 6, Tile::F2),
        (64, 16, 22, Tile::F4),
        (128, 8, 11, Tile::F4),
        (256, 4, 6, Tile::F2),
    ] {
        let g = conv3x3(n, c, (h, w), c, (1, 1));
        let [x, wt, dy] = conv_inputs(&g);
        let mut y = vec![0f32; g.y_len()];
        let mut dx = vec![0f32; g.x_len()];
        let mut dw = vec![0f32; g.w_len()];
        for pass in ["fwd", "bwd-d", "bwd-w"] {
            let mut t = [Vec::new(), Vec::new()];
            // One warm-up call of each, then the pairs.
            for r in 0..2 * pairs + 2 {
                let narrow = r % 2 == 0;
                force_narrow_transforms(narrow);
                let s = Instant::now();
                match pass {
                    "fwd" => winograd::forward(&g, tile, &x, &wt, std::hint::black_box(&mut y)),
                    "bwd-d" => {
                        winograd::backward_data(&g, tile, &dy, &wt, std::hint::black_box(&mut dx))
                    }
                    _ => {
                        winograd::backward_weight(&g, tile, &x, &dy, std::hint::black_box(&mut dw))
                    }
                }
                if r >= 2 {
                    t[usize::from(!narrow)].push(s.elapsed().as_secs_f64());
                }
            }
            force_narrow_transforms(false);
            let mut ratio: Vec<f64> = t[0].iter().zip(&t[1]).map(|(a, b)| a / b).collect();
            ratio.sort_by(f64::total_cmp);
            let q = |f: f64| ratio[((ratio.len() - 1) as f64 * f).round() as usize];
            println!(
                "| {c}→{c} at {h}×{w} | {tile:?} | {pass} | {:.2} | {:.2} | {:.2} [{:.2}, {:.2}] |",
                median(&mut t[0]) * 1e3,
                median(&mut t[1]) * 1e3,
                q(0.5),
                q(0.25),
                q(0.75)
            );
        }
    }
}
