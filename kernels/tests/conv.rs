//! Fast convolution kernels against the naive reference, the adjoint identities, bitwise
//! determinism across thread counts, and hand-computed examples.

mod common;

use common::{abs, assert_close, dot, Rng};
use lieposenet_kernels::conv::{
    conv2d_backward_data_tuned, conv2d_backward_weight_tuned, conv2d_forward_tuned, Tuning,
};
use lieposenet_kernels::{naive, Conv2dGeom};
use proptest::prelude::*;

fn geom(
    n: usize,
    c_in: usize,
    hw: (usize, usize),
    c_out: usize,
    k: (usize, usize),
    s: (usize, usize),
    p: (usize, usize),
) -> Conv2dGeom {
    Conv2dGeom {
        n,
        c_in,
        h: hw.0,
        w: hw.1,
        c_out,
        kh: k.0,
        kw: k.1,
        sh: s.0,
        sw: s.1,
        ph: p.0,
        pw: p.1,
    }
}

/// Splits that force one-column blocks, one image per task, many dW blocks and one-pixel
/// K chunks...
fn tiny_many_groups() -> Tuning {
    Tuning {
        col_budget: 1,
        min_tile_pixels: 1,
        min_tasks: 64,
        kb_min: 1,
        kb_max_blocks: 5,
        bw_target_tasks: 64,
        bw_chunk: 1,
        a_split: usize::MAX,
        super_budget: 1,
        bw_private: 0,
        bw_ranges: 1,
        taps: None,
    }
}

/// ... and odd-sized blocks spanning images, a single dW block and uneven K chunks.
fn tiny_one_group() -> Tuning {
    Tuning {
        col_budget: 40,
        min_tile_pixels: 7,
        min_tasks: 1,
        kb_min: 1000,
        kb_max_blocks: 1,
        bw_target_tasks: 1,
        bw_chunk: 5,
        a_split: usize::MAX,
        super_budget: 1 << 20,
        bw_private: 0,
        bw_ranges: 1,
        taps: None,
    }
}

/// Backward-weight by pixel ranges on any dW: `ranges` fixed ranges of `chunk` pixels each.
fn by_ranges(ranges: usize, chunk: usize) -> Tuning {
    Tuning {
        bw_private: usize::MAX,
        bw_ranges: ranges,
        bw_chunk: chunk,
        ..Tuning::default()
    }
}

/// Row splits (output channels / input-channel groups) on any weights, with super-blocks of
/// `super_budget` and at least `min_tasks` tasks.
fn by_rows(super_budget: usize, min_tasks: usize) -> Tuning {
    Tuning {
        a_split: 0,
        super_budget,
        min_tasks,
        ..Tuning::default()
    }
}

fn tunings() -> [Tuning; 7] {
    [
        Tuning::default(),
        tiny_many_groups(),
        tiny_one_group(),
        // One-panel super-blocks and one panel per task ...
        by_rows(1, 64),
        // ... and odd super-blocks spanning images, one task.
        by_rows(40, 1),
        // More ranges than pixels, one-pixel chunks ...
        by_ranges(13, 1),
        // ... and uneven chunks in two ranges.
        by_ranges(2, 7),
    ]
}

/// Random geometries over the ranges of the brief; `h`, `w` are raised where needed so that
/// the padded image holds at least one window.
fn any_geom() -> impl Strategy<Value = Conv2dGeom> {
    let ksize = || prop_oneof![4 => 1..=4usize, 1 => Just(7usize)];
    (
        (1..=3usize, 1..=6usize, 1..=6usize),
        (1..=12usize, 1..=12usize),
        (ksize(), ksize()),
        (1..=3usize, 1..=3usize),
        (0..=3usize, 0..=3usize),
    )
        .prop_map(|((n, ci, co), (h, w), (kh, kw), (sh, sw), (ph, pw))| {
            let h = h.max(kh.saturating_sub(2 * ph));
            let w = w.max(kw.saturating_sub(2 * pw));
            geom(n, ci, (h, w), co, (kh, kw), (sh, sw), (ph, pw))
        })
}

struct Data {
    x: Vec<f32>,
    w: Vec<f32>,
    dy: Vec<f32>,
}

fn data(g: &Conv2dGeom, seed: u64) -> Data {
    let mut r = Rng::new(seed);
    Data {
        x: r.vec(g.x_len()),
        w: r.vec(g.w_len()),
        dy: r.vec(g.y_len()),
    }
}

/// The forward by kernel taps, forced on any geometry, with one task or many.
fn tap_tunings() -> [Tuning; 2] {
    [
        Tuning {
            taps: Some(true),
            ..Tuning::default()
        },
        Tuning {
            taps: Some(true),
            min_tasks: 64,
            ..Tuning::default()
        },
    ]
}

fn check_forward(g: &Conv2dGeom, d: &Data) {
    let mut want = vec![0.0; g.y_len()];
    let mut mag = vec![0.0; g.y_len()];
    naive::conv2d_forward(g, &d.x, &d.w, &mut want);
    naive::conv2d_forward(g, &abs(&d.x), &abs(&d.w), &mut mag);
    for t in tunings().into_iter().chain(tap_tunings()) {
        let mut got = vec![f32::NAN; g.y_len()]; // must be overwritten
        conv2d_forward_tuned(g, &t, &d.x, &d.w, &mut got);
        assert_close(
            &format!("forward {g:?} {t:?}"),
            &got,
            &want,
            &mag,
            g.c_in * g.kh * g.kw,
        );
    }
}

fn check_backward_data(g: &Conv2dGeom, d: &Data) {
    let mut want = vec![0.0; g.x_len()];
    let mut mag = vec![0.0; g.x_len()];
    naive::conv2d_backward_data(g, &d.dy, &d.w, &mut want);
    naive::conv2d_backward_data(g, &abs(&d.dy), &abs(&d.w), &mut mag);
    let terms = g.c_out * g.kh * g.kw;
    for t in tunings().into_iter().chain(tap_tunings()) {
        let mut got = vec![f32::NAN; g.x_len()];
        conv2d_backward_data_tuned(g, &t, &d.dy, &d.w, &mut got);
        assert_close(
            &format!("backward-data {g:?} {t:?}"),
            &got,
            &want,
            &mag,
            terms,
        );
    }
}

fn check_backward_weight(g: &Conv2dGeom, d: &Data) {
    let mut want = vec![0.0; g.w_len()];
    let mut mag = vec![0.0; g.w_len()];
    naive::conv2d_backward_weight(g, &d.x, &d.dy, &mut want);
    naive::conv2d_backward_weight(g, &abs(&d.x), &abs(&d.dy), &mut mag);
    let terms = g.n * g.out_h() * g.out_w();
    for t in tunings() {
        let mut got = vec![f32::NAN; g.w_len()];
        conv2d_backward_weight_tuned(g, &t, &d.x, &d.dy, &mut got);
        assert_close(
            &format!("backward-weight {g:?} {t:?}"),
            &got,
            &want,
            &mag,
            terms,
        );
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

    #[test]
    fn forward_matches_naive(g in any_geom(), seed in any::<u64>()) {
        check_forward(&g, &data(&g, seed));
    }

    #[test]
    fn backward_data_matches_naive(g in any_geom(), seed in any::<u64>()) {
        check_backward_data(&g, &data(&g, seed));
    }

    #[test]
    fn backward_weight_matches_naive(g in any_geom(), seed in any::<u64>()) {
        check_backward_weight(&g, &data(&g, seed));
    }

    /// ⟨conv(x, w), dy⟩ = ⟨x, bwd_data(dy, w)⟩ = ⟨w, bwd_weight(x, dy)⟩, with the fast
    /// kernels' f32 outputs and f64 inner products.
    #[test]
    fn adjoint_identities(g in any_geom(), seed in any::<u64>()) {
        let d = data(&g, seed);
        let mut y = vec![0.0; g.y_len()];
        let mut dx = vec![0.0; g.x_len()];
        let mut dw = vec![0.0; g.w_len()];
        lieposenet_kernels::conv2d_forward(&g, &d.x, &d.w, &mut y);
        lieposenet_kernels::conv2d_backward_data(&g, &d.dy, &d.w, &mut dx);
        lieposenet_kernels::conv2d_backward_weight(&g, &d.x, &d.dy, &mut dw);
        let a = dot(&y, &d.dy);
        let b = dot(&d.x, &dx);
        let c = dot(&d.w, &dw);
        // Σ|x||w||dy| over all products bounds each side; each f32 output carries at most
        // (terms + 2) ε relative error of its own magnitude.
        let mut mag_y = vec![0.0; g.y_len()];
        naive::conv2d_forward(&g, &abs(&d.x), &abs(&d.w), &mut mag_y);
        let mag = dot(&mag_y, &abs(&d.dy));
        let terms = (g.c_in * g.kh * g.kw).max(g.c_out * g.kh * g.kw).max(g.n * g.out_h() * g.out_w());
        let tol = (terms as f64 + 2.0) * f32::EPSILON as f64 * mag + 1e-30;
        prop_assert!((a - b).abs() <= tol, "<y,dy>={a} <x,dx>={b} tol={tol} {g:?}");
        prop_assert!((a - c).abs() <= tol, "<y,dy>={a} <w,dw>={c} tol={tol} {g:?}");
    }
}

/// The ResNet34 shapes (on small images) and corner cases the random ranges reach rarely.
#[test]
fn resnet_shapes_and_corners() {
    let cases = [
        geom(2, 3, (37, 45), 8, (7, 7), (2, 2), (3, 3)), // stem
        geom(2, 8, (19, 23), 8, (3, 3), (1, 1), (1, 1)), // basic block
        geom(2, 8, (19, 23), 16, (3, 3), (2, 2), (1, 1)), // downsampling block
        geom(2, 8, (19, 23), 16, (1, 1), (2, 2), (0, 0)), // projection shortcut
        geom(3, 16, (10, 12), 8, (1, 1), (1, 1), (0, 0)), // pointwise fast path
        geom(1, 2, (1, 1), 3, (1, 1), (1, 1), (0, 0)),   // 1×1 image
        geom(1, 2, (1, 1), 3, (3, 3), (1, 1), (1, 1)),   // 1×1 image, padded 3×3
        geom(2, 2, (3, 5), 2, (2, 2), (3, 3), (4, 4)),   // padding ≥ kernel
        geom(1, 1, (5, 9), 2, (5, 9), (1, 1), (0, 0)),   // output 1×1, rectangular kernel
        geom(1, 3, (2, 17), 2, (1, 7), (1, 3), (0, 3)),  // rectangular everything
        geom(2, 2, (9, 9), 2, (2, 2), (3, 3), (0, 0)),   // stride > kernel: unread pixels
        geom(1, 1, (1, 40), 1, (1, 7), (1, 1), (0, 3)),  // one-row image
        geom(1, 2, (5, 71), 4, (3, 3), (2, 2), (1, 1)),  // stride-2 rows of 36: SIMD gathers
        geom(1, 1, (3, 34), 2, (1, 1), (2, 2), (0, 0)),  // ... whose last read ends at x's end
    ];
    for (i, g) in cases.iter().enumerate() {
        let d = data(g, 1000 + i as u64);
        check_forward(g, &d);
        check_backward_data(g, &d);
        check_backward_weight(g, &d);
    }
}

/// Wide images make several tiles per image under the default tuning too.
#[test]
fn default_tuning_with_several_tiles() {
    let g = geom(1, 3, (40, 300), 4, (7, 7), (2, 2), (3, 3));
    let d = data(&g, 7);
    check_forward(&g, &d);
    check_backward_data(&g, &d);
    check_backward_weight(&g, &d);
}

/// Empty batches and channels are legal and write nothing they should not.
#[test]
fn empty_shapes() {
    for g in [
        geom(0, 3, (5, 5), 4, (3, 3), (1, 1), (1, 1)),
        geom(2, 0, (5, 5), 4, (3, 3), (1, 1), (1, 1)),
        geom(2, 3, (5, 5), 0, (3, 3), (1, 1), (1, 1)),
    ] {
        let d = data(&g, 3);
        let mut y = vec![f32::NAN; g.y_len()];
        let mut dx = vec![f32::NAN; g.x_len()];
        let mut dw = vec![f32::NAN; g.w_len()];
        lieposenet_kernels::conv2d_forward(&g, &d.x, &d.w, &mut y);
        lieposenet_kernels::conv2d_backward_data(&g, &d.dy, &d.w, &mut dx);
        lieposenet_kernels::conv2d_backward_weight(&g, &d.x, &d.dy, &mut dw);
        // With no input channels the output is an empty sum; with no output channels the
        // input gradient is; with no images the weight gradient is.
        assert!(y.iter().all(|&v| v == 0.0), "{g:?}");
        assert!(dx.iter().all(|&v| v == 0.0), "{g:?}");
        assert!(dw.iter().all(|&v| v == 0.0), "{g:?}");
    }
}

/// Same bits for 1, 2 and 3 threads, for every tuning and all three kernels.
#[test]
fn bitwise_independent_of_thread_count() {
    let shapes = [
        geom(3, 4, (11, 13), 5, (3, 3), (1, 1), (1, 1)),
        geom(5, 3, (23, 17), 4, (7, 7), (2, 2), (3, 3)),
        geom(4, 6, (9, 9), 3, (1, 1), (1, 1), (0, 0)),
    ];
    for g in shapes {
        let d = data(&g, 99);
        for t in tunings().into_iter().chain(tap_tunings()) {
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                pool.install(|| {
                    let mut y = vec![0.0; g.y_len()];
                    let mut dx = vec![0.0; g.x_len()];
                    let mut dw = vec![0.0; g.w_len()];
                    conv2d_forward_tuned(&g, &t, &d.x, &d.w, &mut y);
                    conv2d_backward_data_tuned(&g, &t, &d.dy, &d.w, &mut dx);
                    conv2d_backward_weight_tuned(&g, &t, &d.x, &d.dy, &mut dw);
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    (bits(&y), bits(&dx), bits(&dw))
                })
            };
            let one = run(1);
            assert!(one == run(2), "{g:?} {t:?}: 1 vs 2 threads");
            assert!(one == run(3), "{g:?} {t:?}: 1 vs 3 threads");
        }
    }
}

/// x = 1..9 (3×3), w = [[1,2],[3,4]], stride 2, padding 1, worked by hand:
/// y(0,0) = 4·1; y(0,1) = 3·2 + 4·3; y(1,0) = 2·4 + 4·7; y(1,1) = 1·5 + 2·6 + 3·8 + 4·9.
/// With dy = 1: dx(iy,ix) = w(ky(iy), kx(ix)) with ky = [1,0,1] by row (each input pixel
/// is read by exactly one tap); dw(ky,kx) sums the pixels each tap reads over the 4 windows.
#[test]
fn hand_computed_example() {
    let g = geom(1, 1, (3, 3), 1, (2, 2), (2, 2), (1, 1));
    let x: Vec<f32> = (1..=9).map(|v| v as f32).collect();
    let w = [1.0, 2.0, 3.0, 4.0];
    let ones = [1.0; 4];
    let y_want = [4.0, 18.0, 36.0, 77.0];
    let dx_want = [4.0, 3.0, 4.0, 2.0, 1.0, 2.0, 4.0, 3.0, 4.0];
    let dw_want = [5.0, 4.0 + 6.0, 2.0 + 8.0, 1.0 + 3.0 + 7.0 + 9.0];

    let (mut y, mut dx, mut dw) = ([0.0; 4], [0.0; 9], [0.0; 4]);
    naive::conv2d_forward(&g, &x, &w, &mut y);
    naive::conv2d_backward_data(&g, &ones, &w, &mut dx);
    naive::conv2d_backward_weight(&g, &x, &ones, &mut dw);
    assert_eq!(y, y_want);
    assert_eq!(dx, dx_want);
    assert_eq!(dw, dw_want);

    let (mut y, mut dx, mut dw) = ([0.0; 4], [0.0; 9], [0.0; 4]);
    lieposenet_kernels::conv2d_forward(&g, &x, &w, &mut y);
    lieposenet_kernels::conv2d_backward_data(&g, &ones, &w, &mut dx);
    lieposenet_kernels::conv2d_backward_weight(&g, &x, &ones, &mut dw);
    assert_eq!(y, y_want);
    assert_eq!(dx, dx_want);
    assert_eq!(dw, dw_want);
}

/// Two channels in, two out, stride 1, no padding, by hand: x0 = [[1,2],[3,4]],
/// x1 = [[0,1],[1,0]]; 2×2 kernels make a 1×1 output, a plain dot product per out channel.
#[test]
fn hand_computed_channels() {
    let g = geom(1, 2, (2, 2), 2, (2, 2), (1, 1), (0, 0));
    let x = [1.0, 2.0, 3.0, 4.0, 0.0, 1.0, 1.0, 0.0];
    // out 0 takes x0's trace and x1 as is; out 1 is the negated sum of x0.
    let w = [
        1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0, 0.0, 0.0, 0.0, 0.0,
    ];
    let want = [(1.0 + 4.0) + (1.0 + 1.0), -(1.0 + 2.0 + 3.0 + 4.0)];
    let mut y = [0.0; 2];
    naive::conv2d_forward(&g, &x, &w, &mut y);
    assert_eq!(y, want);
    lieposenet_kernels::conv2d_forward(&g, &x, &w, &mut y);
    assert_eq!(y, want);
}

/// Layer4 of ResNet34 at 64×85 input (2×3 pixels, half the taps in the padding) takes the
/// tap path by default, and matches the naive kernel there.
#[test]
fn small_plane_layer_takes_the_tap_path() {
    let g = geom(2, 128, (2, 3), 256, (3, 3), (1, 1), (1, 1));
    assert!(lieposenet_kernels::conv::taps::pays(&g));
    assert!(!lieposenet_kernels::conv::taps::pays(&geom(
        2,
        128,
        (16, 22),
        256,
        (3, 3),
        (1, 1),
        (1, 1)
    )));
    check_forward(&g, &data(&g, 7));
    check_backward_data(&g, &data(&g, 8));
}

#[test]
fn geometry_sizes_and_flops() {
    // ResNet34 stem at 256×341: 7×7/2/3 gives 128×171.
    let g = geom(1, 3, (256, 341), 64, (7, 7), (2, 2), (3, 3));
    assert_eq!((g.out_h(), g.out_w()), (128, 171));
    assert_eq!(g.flops(), 2.0 * 64.0 * (128.0 * 171.0) * 147.0);
    let g = geom(1, 1, (7, 7), 1, (3, 3), (3, 3), (0, 0));
    assert_eq!((g.out_h(), g.out_w()), (2, 2)); // floor mode: (7 - 3) / 3 + 1
}

#[test]
#[should_panic(expected = "smaller than the kernel")]
fn window_larger_than_padded_image_panics() {
    geom(1, 1, (2, 2), 1, (5, 5), (1, 1), (1, 1)).out_h();
}

#[test]
#[should_panic(expected = "wrong length")]
fn wrong_buffer_length_panics() {
    let g = geom(1, 1, (3, 3), 1, (3, 3), (1, 1), (1, 1));
    let mut y = vec![0.0; 8];
    lieposenet_kernels::conv2d_forward(&g, &[0.0; 9], &[0.0; 9], &mut y);
}

/// Forward and backward-weight sum every output element over K in one fixed order, whatever
/// the blocking: every tuning gives the default tuning's bits, except that backward-weight by
/// pixel ranges (small dW) sums range by range, so its bits follow the range count only (not
/// the chunking). (Backward-data's col2im order follows the column chunks, so it is only
/// bit-stable per tuning, as tested above.)
#[test]
fn forward_and_weight_bits_independent_of_tuning() {
    for g in [
        geom(3, 4, (11, 13), 5, (3, 3), (1, 1), (1, 1)),
        geom(2, 3, (23, 17), 9, (7, 7), (2, 2), (3, 3)),
        geom(5, 6, (2, 3), 17, (3, 3), (1, 1), (1, 1)),
    ] {
        let d = data(&g, 5);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let run = |t: &Tuning| {
            let mut y = vec![0.0; g.y_len()];
            let mut dw = vec![0.0; g.w_len()];
            conv2d_forward_tuned(&g, t, &d.x, &d.w, &mut y);
            conv2d_backward_weight_tuned(&g, t, &d.x, &d.dy, &mut dw);
            (bits(&y), bits(&dw))
        };
        let want = run(&Tuning::default());
        let kk = g.c_in * g.kh * g.kw;
        for t in tunings() {
            let got = run(&t);
            assert!(got.0 == want.0, "forward {g:?} {t:?}");
            // The tuning that sums dW in the same order with default blocks otherwise.
            let same_order = if g.c_out * kk <= t.bw_private {
                Tuning {
                    bw_private: usize::MAX,
                    bw_ranges: t.bw_ranges,
                    ..Tuning::default()
                }
            } else {
                Tuning {
                    bw_private: 0,
                    ..Tuning::default()
                }
            };
            assert!(got.1 == run(&same_order).1, "backward-weight {g:?} {t:?}");
        }
    }
}

/// Inference's prepared weights give the bits of the unprepared scaled forward on every
/// algorithm (Winograd F4 and the small-plane tile, taps, im2col, row split; and, forced, on
/// every Winograd tile), are reused across inputs, and are refused for a geometry that runs
/// another algorithm.
#[test]
fn prepared_forward_equals_scaled_forward() {
    use lieposenet_kernels::{conv2d_forward_prepared, conv2d_forward_scaled, PreparedConv};
    let cases = [
        geom(32, 64, (16, 22), 64, (3, 3), (1, 1), (1, 1)), // Winograd F4
        geom(32, 256, (4, 6), 256, (3, 3), (1, 1), (1, 1)), // F2 (F4x3 on the AVX2 kernel)
        geom(2, 512, (2, 3), 512, (3, 3), (1, 1), (1, 1)),  // taps (mostly padding)
        geom(2, 3, (21, 19), 16, (7, 7), (2, 2), (3, 3)),   // im2col, stem-like
        geom(2, 160, (7, 9), 280, (3, 3), (2, 2), (1, 1)),  // im2col, row split
        geom(2, 8, (9, 9), 12, (1, 1), (2, 2), (0, 0)),     // 1x1 stride 2
    ];
    let fwd = |g: &Conv2dGeom| {
        let a = lieposenet_kernels::conv_algorithm(g);
        a.split(" / ").next().unwrap().to_string()
    };
    let algos: Vec<String> = cases.iter().map(fwd).collect();
    for a in ["wino F4", "direct"] {
        assert!(algos.iter().any(|b| b == a), "no case runs {a}: {algos:?}");
    }
    // The small-plane case picks its tile by the cost model of this CPU's microkernel.
    assert!(
        matches!(algos[1].as_str(), "wino F2" | "wino F4x3"),
        "{algos:?}"
    );
    // Every Winograd tile, forced: prepared = scaled, bit for bit.
    {
        use lieposenet_kernels::micro::Micro;
        use lieposenet_kernels::winograd::{self, Tile};
        let g = geom(3, 16, (7, 9), 24, (3, 3), (1, 1), (1, 1));
        let mut r = Rng::new(77);
        let (w, x) = (r.vec(g.w_len()), r.vec(g.x_len()));
        let scale: Vec<f32> = (0..g.c_out)
            .map(|i| 0.75 + (i % 5) as f32 * 0.125)
            .collect();
        let micro = Micro::active();
        for tile in Tile::ALL {
            let plan = winograd::Plan::new(micro, &g, tile);
            let u = plan.prepare_forward_scaled(&w, &scale);
            let mut want = vec![0.0; g.y_len()];
            plan.forward_scaled(&x, &w, &scale, &mut want);
            let mut got = vec![f32::NAN; g.y_len()];
            plan.forward_prepared(&u, &x, &mut got);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{tile:?}: prepared forward differs"
            );
        }
    }
    for g in &cases {
        let mut r = Rng::new(g.c_in as u64 * 31 + g.h as u64);
        let w = r.vec(g.w_len());
        let scale: Vec<f32> = (0..g.c_out).map(|i| 0.5 + (i % 7) as f32 * 0.25).collect();
        let p = PreparedConv::new(g, &w, &scale);
        assert!(p.fits(g), "{g:?}");
        for _ in 0..2 {
            let x = r.vec(g.x_len());
            let mut want = vec![0.0; g.y_len()];
            conv2d_forward_scaled(g, &x, &w, &scale, &mut want);
            let mut got = vec![f32::NAN; g.y_len()];
            conv2d_forward_prepared(g, &p, &x, &mut got);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{g:?}: prepared forward differs"
            );
        }
    }
    // A small plane runs the F4 layer another way: not the same prepared weights.
    let big = cases[0];
    let tiny = geom(32, 64, (1, 1), 64, (3, 3), (1, 1), (1, 1));
    let p = PreparedConv::new(&big, &Rng::new(5).vec(big.w_len()), &[1.0; 64]);
    assert_ne!(fwd(&tiny), fwd(&big));
    assert!(!p.fits(&tiny), "another algorithm");
    let other = geom(32, 64, (16, 22), 65, (3, 3), (1, 1), (1, 1));
    assert!(!p.fits(&other), "another weight shape");
}
