//! The timings `benches/winograd_fit.py` fits the cost model's factor for the 16-tile
//! transforms to (`winograd::modelled_terms`): every Winograd tile on every 3×3 stride-1 layer
//! of ResNet34 at 64×85 and 128×171 (batch 32) and 256×341 (batch 16), forward, backward-data,
//! backward-weight and inference (weights transformed once), run round-robin (median of
//! `BENCH_REPS`, default 5), with the model's three terms, one line per layer, pass and tile
//! (ms). Also the direct kernels' times and modelled times, so the script can score `choose`
//! (`LIEPOSENET_WINOGRAD=off` makes the "direct" lines the direct kernel, not the choice).
//!
//!     LIEPOSENET_WINOGRAD=off cargo bench -p lieposenet-kernels --bench winograd_fit > target/winograd_fit_1.txt
use lieposenet_kernels::micro::Micro;
use lieposenet_kernels::testdata::{conv_inputs, conv_square};
use lieposenet_kernels::winograd::{self, choose, modelled_ns, modelled_terms, Pass, Plan, Tile};
use lieposenet_kernels::{conv2d_backward_data, conv2d_backward_weight, conv2d_forward};
use std::hint::black_box;
use std::time::Instant;

/// Median ms of each closure, run round-robin `reps` times after one warm-up each.
fn round_robin(reps: usize, fs: &mut [Box<dyn FnMut() + '_>]) -> Vec<f64> {
    fs.iter_mut().for_each(|f| f());
    let mut t = vec![Vec::new(); fs.len()];
    for _ in 0..reps {
        for (i, f) in fs.iter_mut().enumerate() {
            let s = Instant::now();
            f();
            t[i].push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    t.into_iter()
        .map(|mut v| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        })
        .collect()
}

fn main() {
    lieposenet_kernels::memory::tune_allocator();
    let reps = std::env::var("BENCH_REPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    println!(
        "# isa {:?}; n c h w pass method ms gemm_ms data_ms weights_ms wide modelled_ms chosen",
        Micro::active().isa
    );
    let passes = [
        ("fwd", Pass::Forward),
        ("bwd-d", Pass::BackwardData),
        ("bwd-w", Pass::BackwardWeight),
        ("inf", Pass::Inference),
    ];
    for (n, h, w) in [(32usize, 64usize, 85usize), (32, 128, 171), (16, 256, 341)] {
        // The stem (stride 2) and the max-pool (stride 2) before layer 1.
        let (mut h, mut w) = (h.div_ceil(2).div_ceil(2), w.div_ceil(2).div_ceil(2));
        for c in [64usize, 128, 256, 512] {
            let g = conv_square(n, c, (h, w), c, (3, 1, 1));
            let [x, wt, dy] = conv_inputs(&g);
            let ones = vec![1.0f32; c];
            for (name, pass) in passes {
                let (g, x, wt, dy) = (&g, &x, &wt, &dy);
                let mut out = vec![0f32; g.x_len().max(g.y_len()).max(g.w_len())];
                let out = &mut out;
                // Method 0 is the direct kernel (Winograd off), then each tile.
                let mut fs: Vec<Box<dyn FnMut() + '_>> = Vec::new();
                let o = out.as_mut_ptr();
                for m in 0..=Tile::ALL.len() {
                    let tile = m.checked_sub(1).map(|i| Tile::ALL[i]);
                    // SAFETY: the closures run one at a time, each writing the pass's output
                    // length of `out`.
                    let buf = |len: usize| unsafe { std::slice::from_raw_parts_mut(o, len) };
                    let prepared = (pass == Pass::Inference)
                        .then(|| {
                            tile.map(|t| {
                                let p = Plan::new(Micro::active(), g, t);
                                (p, p.prepare_forward_scaled(wt, &ones))
                            })
                        })
                        .flatten();
                    fs.push(Box::new(move || match (pass, tile) {
                        (Pass::Forward | Pass::Inference, None) => {
                            conv2d_forward(g, x, wt, black_box(buf(g.y_len())))
                        }
                        (Pass::Inference, Some(_)) => {
                            let (p, u) = prepared.as_ref().unwrap();
                            p.forward_prepared(u, x, black_box(buf(g.y_len())))
                        }
                        (Pass::Forward, Some(t)) => {
                            winograd::forward(g, t, x, wt, black_box(buf(g.y_len())))
                        }
                        (Pass::BackwardData, None) => {
                            conv2d_backward_data(g, dy, wt, black_box(buf(g.x_len())))
                        }
                        (Pass::BackwardData, Some(t)) => {
                            winograd::backward_data(g, t, dy, wt, black_box(buf(g.x_len())))
                        }
                        (Pass::BackwardWeight, None) => {
                            conv2d_backward_weight(g, x, dy, black_box(buf(g.w_len())))
                        }
                        (Pass::BackwardWeight, Some(t)) => {
                            winograd::backward_weight(g, t, x, dy, black_box(buf(g.w_len())))
                        }
                    }));
                }
                let ms = round_robin(reps, &mut fs);
                drop(fs);
                let chosen = choose(g, pass);
                for (m, t) in ms.iter().enumerate() {
                    let tile = m.checked_sub(1).map(|i| Tile::ALL[i]);
                    let ([gm, da, we], wide) = match tile {
                        Some(tl) => modelled_terms(g, pass, tl),
                        None => ([f64::NAN; 3], false),
                    };
                    println!(
                        "{n} {c} {h} {w} {name} {} {t:.4} {:.4} {:.4} {:.4} {} {:.4} {}",
                        tile.map_or("direct".to_string(), |t| format!("{t:?}")),
                        gm * 1e-6,
                        da * 1e-6,
                        we * 1e-6,
                        wide as u8,
                        modelled_ns(g, pass, tile) * 1e-6,
                        (chosen == tile) as u8,
                    );
                }
            }
            h = h.div_ceil(2);
            w = w.div_ceil(2);
        }
    }
}
