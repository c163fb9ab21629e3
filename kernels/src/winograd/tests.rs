use super::backward_weight::bw_private_pays;
use super::*;
use crate::micro::Micro;
use crate::testdata::{conv3x3, fill};

/// The register transposes (tile loads, output stores, dy loads) give exactly the bits
/// of the scalar data movement, on every 3-kernel pass, both tiles, full and partial edge
/// tiles and channel counts that are not multiples of 8. (The only test in this binary
/// that runs Winograd, so the switch cannot leak into another test.)
#[test]
fn backward_weight_private_path_matches_naive_for_any_thread_count() {
    // Many tiles, few channels: layer 1's path. Both tiles, every microkernel.
    let g = conv3x3(4, 16, (32, 34), 24, (1, 1));
    let (x, dy) = (fill(g.x_len(), 5), fill(g.y_len(), 6));
    let mut want = vec![0.0; g.w_len()];
    crate::naive::conv2d_backward_weight(&g, &x, &dy, &mut want);
    let mag = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    for micro in Micro::all() {
        let isa = (micro.isa, micro.mr, micro.nr);
        for tile in Tile::ALL {
            let (co_r, ci_r) = (
                g.c_out.div_ceil(micro.mr) * micro.mr,
                g.c_in.div_ceil(micro.nr) * micro.nr,
            );
            let tiles = g.n * tile.count(g.out_h(), g.out_w());
            assert!(
                bw_private_pays(tile.points(), co_r * ci_r, tiles),
                "{isa:?} {tile:?}"
            );
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let mut dw = vec![0.0; g.w_len()];
                let plan = Plan::new(micro, &g, tile);
                pool.install(|| plan.backward_weight(&x, &dy, &mut dw));
                dw
            };
            let one = run(1);
            for (i, (&got, &w)) in one.iter().zip(&want).enumerate() {
                assert!(
                    (got - w).abs() <= 1e-4 * mag,
                    "{isa:?} {tile:?} dw[{i}]: {got} vs {w}"
                );
            }
            for threads in [2, 3] {
                let other = run(threads);
                assert!(
                    one.iter()
                        .zip(&other)
                        .all(|(p, q)| p.to_bits() == q.to_bits()),
                    "{isa:?} {tile:?}: 1 vs {threads} threads"
                );
            }
        }
    }
}

#[test]
fn simd_data_movement_equals_scalar() {
    use std::sync::atomic::Ordering;
    for isa in crate::micro::available() {
        if !matches!(isa, Isa::Avx2 | Isa::Avx512) {
            continue;
        }
        let micro = Micro::for_isa(isa);
        for (n, c_in, h, w, c_out, p) in [
            (2, 16, 12, 17, 24, 1),
            (3, 5, 9, 7, 11, 1),
            (1, 9, 8, 8, 8, 0),
            (2, 8, 6, 13, 16, 2),
            // More channels than one stage of the weight transform, and a partial stage.
            (1, 37, 6, 7, 9, 1),
            // Backward-weight's input channels: a group of 16, then one of 8.
            (1, 24, 7, 9, 8, 1),
        ] {
            let g = conv3x3(n, c_in, (h, w), c_out, (p, p));
            let (x, wt, dy) = (fill(g.x_len(), 1), fill(g.w_len(), 2), fill(g.y_len(), 3));
            let scale = fill(g.c_out, 4);
            for tile in Tile::ALL {
                let run = || {
                    let mut y = vec![0.0; g.y_len()];
                    let mut dx = vec![0.0; g.x_len()];
                    let mut dw = vec![0.0; g.w_len()];
                    let plan = Plan::new(micro, &g, tile);
                    let mut ys = vec![0.0; g.y_len()];
                    plan.forward(&x, &wt, &mut y);
                    // Inference's folded batch-norm scales each kernel before its transform.
                    plan.forward_scaled(&x, &wt, &scale, &mut ys);
                    plan.backward_data(&dy, &wt, &mut dx);
                    plan.backward_weight(&x, &dy, &mut dw);
                    [y, ys, dx, dw].map(|v| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>())
                };
                FORCE_SCALAR.store(true, Ordering::Relaxed);
                let scalar = run();
                FORCE_SCALAR.store(false, Ordering::Relaxed);
                let simd = run();
                assert!(scalar == simd, "{isa:?} {tile:?} {g:?}");
            }
        }
    }
}
