//! Loss + gradient for a batch of 64, every loss, single thread: how long the closed-form pose
//! losses take next to a training step (a ResNet34 step at batch 64 takes seconds on a CPU).
//!
//! Run: `cargo bench --bench loss`

use std::hint::black_box;
use std::time::Instant;

use lieposenet::lie::{so3, Se3};
use lieposenet::loss::{self, LOSS_NAMES};
use lieposenet::Pose;
use nalgebra::Vector3;

const BATCH: usize = 64;

/// Deterministic pseudo-random numbers in [-1, 1) (no RNG state shared with anything else).
fn lcg(state: &mut u64) -> f64 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
}

fn main() {
    let mut s = 42u64;
    let targets: Vec<Pose> = (0..BATCH)
        .map(|_| {
            let phi = Vector3::new(lcg(&mut s), lcg(&mut s), lcg(&mut s)) * 2.0;
            let t = Vector3::new(lcg(&mut s), lcg(&mut s), lcg(&mut s)) * 3.0;
            Se3::new(so3::exp(&phi), t).to_pose()
        })
        .collect();
    println!("loss + gradient, batch {BATCH}, one thread");
    for name in LOSS_NAMES {
        let l = loss::build(name).unwrap();
        let k = l.num_outputs();
        let outputs: Vec<f32> = (0..BATCH * k).map(|_| lcg(&mut s) as f32).collect();
        let mut d = vec![0.0f32; BATCH * k];
        let mut dp: Vec<Vec<f32>> = l
            .params()
            .iter()
            .map(|p| vec![0.0; p.value.len()])
            .collect();
        // Warm up, then time enough calls for ~0.2 s.
        for _ in 0..50 {
            black_box(l.value_and_grad(&outputs, &targets, &mut d, &mut dp));
        }
        let mut iters = 100u32;
        let per_call = loop {
            let t0 = Instant::now();
            for _ in 0..iters {
                black_box(l.value_and_grad(black_box(&outputs), &targets, &mut d, &mut dp));
            }
            let el = t0.elapsed().as_secs_f64();
            if el > 0.2 {
                break el / f64::from(iters);
            }
            iters *= 4;
        };
        println!(
            "{name:>16}: {:8.2} µs per batch ({:.1e} of a 4.5 s training step)",
            per_call * 1e6,
            per_call / 4.5
        );
    }
}
