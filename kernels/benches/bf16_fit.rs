//! The timings `winograd::bf16_direct_ns` is fitted to: per 3×3 stride-1 layer of ResNet34 at
//! 64×85 and 128×171 (batch 32) and 256×341 (batch 16 and 1), the bf16 direct forward (weights
//! packed per call), inference (weights packed once) and backward-data (as the forward of the
//! flipped kernel where `conv::backward_data_as_forward` applies, else NaN) beside the f32
//! Winograd tile the cost model picks for each, with the model's times and the fitted bf16
//! cost (all ms; medians of 7), one line per layer. `benches/bf16_fit.py` fits the constants from these lines and scores
//! the choice against the fastest of the two per layer. Needs a CPU with AVX512-BF16.
//!
//!     cargo bench -p lieposenet-kernels --bench bf16_fit > target/bf16_fit.txt
use lieposenet_kernels::bf16;
use lieposenet_kernels::conv::{self, Tuning};
use lieposenet_kernels::micro::Micro;
use lieposenet_kernels::testdata::{conv_inputs, conv_square};
use lieposenet_kernels::winograd::{bf16_direct_ns, choose, modelled_ns, Pass, Plan};
use std::time::Instant;

fn median_ms(f: &mut dyn FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..7)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[3]
}

fn main() {
    lieposenet_kernels::memory::tune_allocator();
    if bf16::available().is_err() {
        eprintln!("bf16_fit: this CPU has no AVX512-BF16");
        return;
    }
    let (bm, fm) = (bf16::micro(), Micro::active());
    let t = Tuning::default();
    println!("# n c h w flops bf16_fwd bf16_inf wino_fwd wino_inf model_fwd model_inf bf16_model_fwd bf16_model_inf bf16_bwd wino_bwd model_bwd bf16_model_bwd (ms)");
    for (n, h, w) in [
        (32usize, 64usize, 85usize),
        (32, 128, 171),
        (16, 256, 341),
        (1, 256, 341),
    ] {
        // The stem (stride 2) and the max-pool (stride 2) before layer 1.
        let (mut h, mut w) = (h.div_ceil(2).div_ceil(2), w.div_ceil(2).div_ceil(2));
        for c in [64usize, 128, 256, 512] {
            let g = conv_square(n, c, (h, w), c, (3, 1, 1));
            let [x, wt, dy] = conv_inputs(&g);
            let mut dx = vec![0f32; g.x_len()];
            let mut y = vec![0f32; g.y_len()];
            let scale = vec![1.0f32; c];
            let b_fwd =
                median_ms(&mut || conv::conv2d_forward_on(bm, &g, &t, &x, &wt, None, &mut y));
            let pa = conv::prepare_forward_scaled_on(bm, &g, &wt, &scale);
            let b_inf = median_ms(&mut || conv::forward_prepared_on(bm, &g, &pa, &x, &mut y));
            // Where the model gives the forward to the f32 direct kernel, NaN (not timed).
            let tf = choose(&g, Pass::Forward);
            let w_fwd = tf.map_or(f64::NAN, |tl| {
                median_ms(&mut || Plan::new(fm, &g, tl).forward(&x, &wt, &mut y))
            });
            let ti = choose(&g, Pass::Inference);
            let w_inf = ti.map_or(f64::NAN, |tl| {
                let p = Plan::new(fm, &g, tl);
                let u = p.prepare_forward_scaled(&wt, &scale);
                median_ms(&mut || p.forward_prepared(&u, &x, &mut y))
            });
            let gt = conv::backward_data_as_forward(&g);
            let b_bwd = gt.map_or(f64::NAN, |_| {
                median_ms(&mut || conv::conv2d_backward_data_on(bm, &g, &t, &dy, &wt, &mut dx))
            });
            let tb = choose(&g, Pass::BackwardData);
            let w_bwd = tb.map_or(f64::NAN, |tl| {
                median_ms(&mut || Plan::new(fm, &g, tl).backward_data(&dy, &wt, &mut dx))
            });
            let ms = |ns: f64| ns * 1e-6;
            println!(
                "{n} {c} {h} {w} {:.4e} {b_fwd:.3} {b_inf:.3} {w_fwd:.3} {w_inf:.3} {:.3} {:.3} {:.3} {:.3} {b_bwd:.3} {w_bwd:.3} {:.3} {:.3}",
                g.flops(),
                ms(modelled_ns(&g, Pass::Forward, tf)),
                ms(modelled_ns(&g, Pass::Inference, ti)),
                ms(bf16_direct_ns(&g, Pass::Forward)),
                ms(bf16_direct_ns(&g, Pass::Inference)),
                ms(modelled_ns(&g, Pass::BackwardData, tb)),
                ms(gt.map_or(f64::NAN, |gt| bf16_direct_ns(&gt, Pass::Forward))),
            );
            h = h.div_ceil(2);
            w = w.div_ceil(2);
        }
    }
}
