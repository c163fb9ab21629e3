//! The kernels' public entry points on tiny shapes, small enough to run under Miri, which checks
//! the `unsafe` inside them (shared output pointers of parallel tiles, packing, microkernels)
//! for out-of-bounds access, aliasing violations, data races and uninitialised reads:
//!
//!     LIEPOSENET_ISA=portable RAYON_NUM_THREADS=2 \
//!     MIRIFLAGS="-Zmiri-disable-isolation -Zmiri-tree-borrows -Zmiri-permissive-provenance -Zmiri-ignore-leaks" \
//!         cargo +nightly miri test -p lieposenet-kernels --test miri
//!
//! (`.ci/run` does this when Miri is installed.) Tree borrows because crossbeam-epoch (under
//! rayon) trips the stricter stacked-borrows model in its own code; ignore-leaks because rayon's
//! global pool threads outlive `main`. Each case is also checked against the naive
//! twin, so the file is an ordinary test on stable too.

use lieposenet_kernels::testdata::{conv_square as geom, xorshift32};
use lieposenet_kernels::{
    conv2d_backward_data, conv2d_backward_weight, conv2d_forward, gemm, global_avgpool_backward,
    global_avgpool_forward, maxpool2d_backward, maxpool2d_forward, naive, Pool2dGeom,
};

/// Deterministic values in [-1, 1) (no dependency on the common test helpers).
fn vals(n: usize, seed: u32) -> Vec<f32> {
    xorshift32(seed.wrapping_mul(2_654_435_761).wrapping_add(1))
        .take(n)
        .map(|s| (s >> 8) as f32 / (1u32 << 23) as f32 - 1.0)
        .collect()
}

fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
            "{what}: element {i}: {x} vs naive {y}"
        );
    }
}

#[test]
fn conv_forward_and_backward_on_tiny_shapes() {
    let cases = [
        geom(2, 2, (5, 4), 3, (3, 1, 1)), // 3×3 same
        geom(1, 2, (5, 5), 2, (3, 2, 1)), // strided
        geom(2, 3, (3, 3), 2, (1, 1, 0)), // 1×1: the plain-GEMM path
        geom(1, 2, (4, 5), 2, (1, 2, 0)), // 1×1 strided
        geom(1, 1, (7, 6), 2, (7, 2, 3)), // stem-like 7×7
    ];
    // Under Miri (~10⁴× slower) the first three: tiled 3×3, strided, and the plain-GEMM path.
    let n = if cfg!(miri) { 3 } else { cases.len() };
    for (i, g) in cases.iter().take(n).enumerate() {
        let (oh, ow) = (g.out_h(), g.out_w());
        let x = vals(g.n * g.c_in * g.h * g.w, 1 + i as u32);
        let w = vals(g.c_out * g.c_in * g.kh * g.kw, 100 + i as u32);
        let dy = vals(g.n * g.c_out * oh * ow, 200 + i as u32);
        let mut y = vec![f32::NAN; dy.len()];
        let mut y0 = vec![0.0; dy.len()];
        conv2d_forward(g, &x, &w, &mut y);
        naive::conv2d_forward(g, &x, &w, &mut y0);
        close(&y, &y0, &format!("forward {g:?}"));
        let mut dx = vec![f32::NAN; x.len()];
        let mut dx0 = vec![0.0; x.len()];
        conv2d_backward_data(g, &dy, &w, &mut dx);
        naive::conv2d_backward_data(g, &dy, &w, &mut dx0);
        close(&dx, &dx0, &format!("backward data {g:?}"));
        let mut dw = vec![f32::NAN; w.len()];
        let mut dw0 = vec![0.0; w.len()];
        conv2d_backward_weight(g, &x, &dy, &mut dw);
        naive::conv2d_backward_weight(g, &x, &dy, &mut dw0);
        close(&dw, &dw0, &format!("backward weight {g:?}"));
    }
}

#[test]
fn pooling_on_tiny_shapes() {
    let g = Pool2dGeom {
        n: 2,
        c: 3,
        h: 5,
        w: 6,
        k: 3,
        s: 2,
        p: 1,
    };
    let x = vals(g.n * g.c * g.h * g.w, 7);
    let len = g.n * g.c * g.out_h() * g.out_w();
    let (mut y, mut a) = (vec![0.0; len], vec![0u32; len]);
    let (mut y0, mut a0) = (vec![0.0; len], vec![0u32; len]);
    maxpool2d_forward(&g, &x, &mut y, &mut a);
    naive::maxpool2d_forward(&g, &x, &mut y0, &mut a0);
    assert_eq!(y, y0);
    assert_eq!(a, a0);
    let dy = vals(len, 8);
    let mut dx = vec![f32::NAN; x.len()];
    let mut dx0 = vec![0.0; x.len()];
    maxpool2d_backward(&g, &dy, &a, &mut dx);
    naive::maxpool2d_backward(&g, &dy, &a0, &mut dx0);
    close(&dx, &dx0, "maxpool backward");

    let (n, c, hw) = (2, 3, 10);
    let x = vals(n * c * hw, 9);
    let (mut y, mut y0) = (vec![0.0; n * c], vec![0.0; n * c]);
    global_avgpool_forward(n, c, hw, &x, &mut y);
    naive::global_avgpool_forward(n, c, hw, &x, &mut y0);
    close(&y, &y0, "avgpool forward");
    let dy = vals(n * c, 10);
    let (mut dx, mut dx0) = (vec![f32::NAN; x.len()], vec![0.0; x.len()]);
    global_avgpool_backward(n, c, hw, &dy, &mut dx);
    naive::global_avgpool_backward(n, c, hw, &dy, &mut dx0);
    close(&dx, &dx0, "avgpool backward");
}

/// Row-major C = A·B over all index triples, in f64.
fn matmul(m: usize, k: usize, n: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
    let mut c = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            c[i * n + j] = (0..k)
                .map(|p| f64::from(a[i * k + p]) * f64::from(b[p * n + j]))
                .sum::<f64>() as f32;
        }
    }
    c
}

#[test]
fn sgemm_on_tiny_shapes_with_strides() {
    for (m, k, n) in [(1, 1, 1), (3, 5, 2), (9, 4, 7), (8, 6, 5)] {
        let a = vals(m * k, (m * 31 + k) as u32);
        let b = vals(k * n, (n * 17 + k) as u32);
        let want = matmul(m, k, n, &a, &b);
        // Row-major everything, beta = 0 over a NaN-filled C.
        let mut c = vec![f32::NAN; m * n];
        gemm::sgemm(
            m, k, n, 1.0, &a, k as isize, 1, &b, n as isize, 1, 0.0, &mut c, n as isize, 1,
        );
        close(&c, &want, &format!("sgemm {m}x{k}x{n}"));
        // A transposed in storage, C column-major, and beta = 1 accumulating.
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let mut cc = vec![0.5f32; m * n];
        gemm::sgemm(
            m, k, n, 2.0, &at, 1, m as isize, &b, n as isize, 1, 1.0, &mut cc, 1, m as isize,
        );
        for i in 0..m {
            for j in 0..n {
                let got = cc[j * m + i];
                let w = 0.5 + 2.0 * want[i * n + j];
                assert!(
                    (got - w).abs() <= 1e-4 * (1.0 + w.abs()),
                    "sgemm transposed {m}x{k}x{n} at ({i},{j}): {got} vs {w}"
                );
            }
        }
    }
}

/// The forward and backward-data by kernel taps (forced: the default picks it only for large
/// weights), whose packed weights start uninitialised and are written in full before use.
#[test]
fn conv_by_taps_on_a_tiny_shape() {
    use lieposenet_kernels::conv::{conv2d_backward_data_tuned, conv2d_forward_tuned, Tuning};
    let g = geom(2, 3, (3, 4), 9, (3, 1, 1));
    let t = Tuning {
        taps: Some(true),
        min_tasks: 2,
        ..Tuning::default()
    };
    let (x, w, dy) = (
        vals(g.x_len(), 21),
        vals(g.w_len(), 22),
        vals(g.y_len(), 23),
    );
    let (mut y, mut want) = (vec![0.0; g.y_len()], vec![0.0; g.y_len()]);
    conv2d_forward_tuned(&g, &t, &x, &w, &mut y);
    naive::conv2d_forward(&g, &x, &w, &mut want);
    close(&y, &want, "taps forward");
    let (mut dx, mut want) = (vec![0.0; g.x_len()], vec![0.0; g.x_len()]);
    conv2d_backward_data_tuned(&g, &t, &dy, &w, &mut dx);
    naive::conv2d_backward_data(&g, &dy, &w, &mut want);
    close(&dx, &want, "taps backward-data");
}

/// Winograd's three passes on square and rectangular tiles (the padded input copy written
/// through `MaybeUninit`, cached scratch panels; backward-weight's one-chunk, chunked and
/// per-range paths), and inference's prepared weights.
#[test]
fn winograd_and_prepared_weights_on_tiny_shapes() {
    use lieposenet_kernels::winograd::{self, Tile};
    use lieposenet_kernels::{conv2d_forward_prepared, conv2d_forward_scaled, PreparedConv};
    // F2 on 6×6 × 2 images is 18 tiles: backward-weight's per-range path (whose sub-chunks
    // are 2 tiles under Miri, so 16 tiles reach it). F4x3 there is 8 tiles, two chunks of 4
    // under Miri; the others fit one chunk.
    let cases = [
        (geom(1, 2, (6, 5), 3, (3, 1, 1)), Tile::F4),
        (geom(2, 1, (6, 6), 1, (3, 1, 1)), Tile::F2),
        (geom(2, 1, (6, 6), 1, (3, 1, 1)), Tile::F4x3),
        (geom(1, 2, (2, 3), 3, (3, 1, 1)), Tile::F2x3),
    ];
    for (i, (g, tile)) in cases.iter().enumerate() {
        let x = vals(g.x_len(), 300 + i as u32);
        let w = vals(g.w_len(), 310 + i as u32);
        let dy = vals(g.y_len(), 320 + i as u32);
        let mut y = vec![f32::NAN; g.y_len()];
        let mut y0 = vec![0.0; g.y_len()];
        winograd::forward(g, *tile, &x, &w, &mut y);
        naive::conv2d_forward(g, &x, &w, &mut y0);
        close(&y, &y0, &format!("winograd forward {g:?}"));
        let mut dx = vec![f32::NAN; g.x_len()];
        let mut dx0 = vec![0.0; g.x_len()];
        winograd::backward_data(g, *tile, &dy, &w, &mut dx);
        naive::conv2d_backward_data(g, &dy, &w, &mut dx0);
        close(&dx, &dx0, &format!("winograd backward data {g:?}"));
        let mut dw = vec![f32::NAN; g.w_len()];
        let mut dw0 = vec![0.0; g.w_len()];
        winograd::backward_weight(g, *tile, &x, &dy, &mut dw);
        naive::conv2d_backward_weight(g, &x, &dy, &mut dw0);
        close(&dw, &dw0, &format!("winograd backward weight {g:?}"));
        let scale = vec![0.5; g.c_out];
        let p = PreparedConv::new(g, &w, &scale);
        let mut yp = vec![f32::NAN; g.y_len()];
        let mut ys = vec![f32::NAN; g.y_len()];
        conv2d_forward_prepared(g, &p, &x, &mut yp);
        conv2d_forward_scaled(g, &x, &w, &scale, &mut ys);
        assert!(
            yp.iter().zip(&ys).all(|(a, b)| a.to_bits() == b.to_bits()),
            "prepared forward {g:?}"
        );
    }
}

#[test]
fn bf16_gemm_on_tiny_shapes() {
    use lieposenet_kernels::bf16::{dp_step, f32_to_bf16, gemm_bf16};
    for (s, &(m, n, k)) in [(1, 1, 1), (3, 5, 3), (9, 33, 4)].iter().enumerate() {
        let to_bf16 = |v: Vec<f32>| v.into_iter().map(f32_to_bf16).collect::<Vec<u16>>();
        let (a, b) = (
            to_bf16(vals(m * k, 40 + s as u32)),
            to_bf16(vals(k * n, 50 + s as u32)),
        );
        let mut c = vals(m * n, 60 + s as u32);
        let mut want = c.clone();
        for (i, row) in want.chunks_exact_mut(n).enumerate() {
            for (j, w) in row.iter_mut().enumerate() {
                *w = (0..k).fold(*w, |acc, p| dp_step(acc, a[i * k + p], b[p * n + j]));
            }
        }
        gemm_bf16(m, n, k, &a, &b, &mut c, true);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<u32>>();
        assert_eq!(bits(&c), bits(&want), "bf16 m={m} n={n} k={k}");
    }
}

#[test]
fn bf16_conv_passes_on_tiny_shapes() {
    // The conv driver on the portable pair kernel (in-place pair conversion of packed panels,
    // edge tiles through the buffer, an odd K), against f32 convolution of the rounded inputs.
    use lieposenet_kernels::bf16::{bf16_to_f32, f32_to_bf16, micro_on, Bf16Path};
    use lieposenet_kernels::conv::{self, Tuning};
    let mk = micro_on(Bf16Path::Portable);
    let t = Tuning::default();
    let g = lieposenet_kernels::Conv2dGeom {
        sw: 2,
        ..geom(1, 3, (4, 5), 9, (3, 1, 1))
    };
    let r = |v: Vec<f32>| {
        v.into_iter()
            .map(|x| bf16_to_f32(f32_to_bf16(x)))
            .collect::<Vec<f32>>()
    };
    let (x, w, dy) = (
        vals(g.x_len(), 70),
        vals(g.w_len(), 71),
        vals(g.y_len(), 72),
    );
    let (xr, wr, dyr) = (r(x.clone()), r(w.clone()), r(dy.clone()));
    let mut y = vec![0f32; g.y_len()];
    let mut want = y.clone();
    conv::conv2d_forward_on(mk, &g, &t, &x, &w, None, &mut y);
    naive::conv2d_forward(&g, &xr, &wr, &mut want);
    close(&y, &want, "bf16 forward");
    let mut dx = vec![0f32; g.x_len()];
    let mut want = dx.clone();
    conv::conv2d_backward_data_on(mk, &g, &t, &dy, &w, &mut dx);
    naive::conv2d_backward_data(&g, &dyr, &wr, &mut want);
    close(&dx, &want, "bf16 backward-data");
    let mut dw = vec![0f32; g.w_len()];
    let mut want = dw.clone();
    conv::conv2d_backward_weight_on(mk, &g, &t, &x, &dy, &mut dw);
    naive::conv2d_backward_weight(&g, &xr, &dyr, &mut want);
    close(&dw, &want, "bf16 backward-weight");
}

#[test]
fn bf16_implicit_conv_passes_on_a_tiny_shape() {
    // The bf16 forward as an implicit GEMM on the input's pair planes (shifted reads past
    // each row and into the slack), the backward-data as that forward of the flipped kernel,
    // a strided forward on the input's phases and a small plane by pixels, against f32
    // convolution of the rounded inputs.
    use lieposenet_kernels::bf16::{bf16_to_f32, f32_to_bf16, micro_on, Bf16Path};
    use lieposenet_kernels::conv::{self, Tuning};
    let mk = micro_on(Bf16Path::Portable);
    let t = Tuning::default();
    // 2 rows of 30 (64 virtual columns for 60 pixels): the implicit route runs. (Odd channel
    // counts, whose pad the unit tests cover on every path, would need planes too large for
    // Miri's pace before the route pays.)
    let g = geom(1, 4, (2, 30), 4, (3, 1, 1));
    assert!(
        conv::runs_implicit(&g)
            && conv::runs_implicit(&conv::backward_data_as_forward(&g).unwrap())
    );
    let r = |v: Vec<f32>| {
        v.into_iter()
            .map(|x| bf16_to_f32(f32_to_bf16(x)))
            .collect::<Vec<f32>>()
    };
    let (x, w, dy) = (
        vals(g.x_len(), 73),
        vals(g.w_len(), 74),
        vals(g.y_len(), 75),
    );
    let (xr, wr, dyr) = (r(x.clone()), r(w.clone()), r(dy.clone()));
    let mut y = vec![0f32; g.y_len()];
    let mut want = y.clone();
    conv::conv2d_forward_on(mk, &g, &t, &x, &w, None, &mut y);
    naive::conv2d_forward(&g, &xr, &wr, &mut want);
    close(&y, &want, "bf16 implicit forward");
    let mut dx = vec![0f32; g.x_len()];
    let mut want = dx.clone();
    conv::conv2d_backward_data_on(mk, &g, &t, &dy, &w, &mut dx);
    naive::conv2d_backward_data(&g, &dyr, &wr, &mut want);
    close(&dx, &want, "bf16 implicit backward-data");
    // Stride 2: the input's four phases (an even row count, so the last phase row is padding).
    let g = lieposenet_kernels::Conv2dGeom {
        sh: 2,
        sw: 2,
        ..geom(1, 4, (4, 62), 3, (3, 1, 1))
    };
    assert!(conv::runs_implicit(&g));
    let (x, w) = (vals(g.x_len(), 76), vals(g.w_len(), 77));
    let mut y = vec![0f32; g.y_len()];
    let mut want = y.clone();
    conv::conv2d_forward_on(mk, &g, &t, &x, &w, None, &mut y);
    naive::conv2d_forward(&g, &r(x), &r(w), &mut want);
    close(&y, &want, "bf16 implicit strided forward");
    // A 2×3 plane: too small for whole vectors of pixels, so by pixels, 64 channels across.
    let g = geom(1, 2, (2, 3), 64, (3, 1, 1));
    assert!(conv::runs_implicit(&g));
    let (x, w) = (vals(g.x_len(), 78), vals(g.w_len(), 79));
    let mut y = vec![0f32; g.y_len()];
    let mut want = y.clone();
    conv::conv2d_forward_on(mk, &g, &t, &x, &w, None, &mut y);
    naive::conv2d_forward(&g, &r(x), &r(w), &mut want);
    close(&y, &want, "bf16 implicit forward by pixels");
}

#[test]
fn bf16_implicit_backward_weight_on_a_tiny_shape() {
    // The backward-weight as an implicit GEMM over pixel pairs (E and O rows read in place at
    // each tap's shift, a short tile of input channels, two ranges of images), against f32
    // convolution of the rounded inputs.
    use lieposenet_kernels::bf16::{bf16_to_f32, f32_to_bf16, micro_on, Bf16Path};
    use lieposenet_kernels::conv;
    let mk = micro_on(Bf16Path::Portable);
    let g = geom(2, 5, (2, 3), 64, (3, 1, 1));
    assert!(conv::backward_weight_implicit_applies(&g, mk));
    let r = |v: Vec<f32>| {
        v.into_iter()
            .map(|x| bf16_to_f32(f32_to_bf16(x)))
            .collect::<Vec<f32>>()
    };
    let (x, dy) = (vals(g.x_len(), 73), vals(g.y_len(), 74));
    let mut dw = vec![0f32; g.w_len()];
    let mut want = dw.clone();
    conv::conv2d_backward_weight_implicit(mk, &g, &x, &dy, &mut dw);
    naive::conv2d_backward_weight(&g, &r(x), &r(dy), &mut want);
    close(&dw, &want, "bf16 implicit backward-weight");
}
