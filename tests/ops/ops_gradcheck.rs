//! Finite-difference gradient checks of every differentiable op (see `common::check_gradients`
//! for the tolerance argument).

use crate::common::{bn_store, check_gradients, param, Rng};
use lieposenet::ops::{self, conv2d::ConvCfg, Mode};
use lieposenet::{ParamStore, Tape, Tensor};

const H: f32 = 1e-2;
const TOL: f64 = 3e-3;

#[allow(clippy::too_many_arguments)]
fn conv_case(n: usize, cin: usize, h: usize, w: usize, cout: usize, k: usize, s: usize, p: usize) {
    let mut rng = Rng::new((n * 1000 + cin * 100 + k * 10 + s + p) as u64);
    check_conv(
        &mut rng,
        &[cout, cin, k, k],
        &[n, cin, h, w],
        ConvCfg::new(s, p),
    );
}

/// Checks conv2d's gradients for a random weight of `w_shape` and input of `x_shape`.
fn check_conv(rng: &mut Rng, w_shape: &[usize], x_shape: &[usize], cfg: ConvCfg) {
    let mut store = ParamStore::new();
    let wid = param(&mut store, "w", rng.tensor(w_shape, 0.5));
    let x = rng.tensor(x_shape, 1.0);
    check_gradients(
        &|t: &mut Tape, ps: &mut ParamStore, x| ops::conv2d(t, ps, x, wid, cfg),
        &store,
        &x,
        H,
        TOL,
    );
}

/// ResNet's square convolutions: the 7×7 stem, the 3×3 block convs at strides 1 and 2, and
/// the 1×1 stride-2 downsample.
#[test]
fn conv2d_square_kernels() {
    // (batch, channels in, height, width, channels out, kernel, stride, padding)
    for (n, cin, h, w, cout, k, s, p) in [
        (2, 2, 9, 8, 3, 7, 2, 3),
        (2, 3, 6, 5, 4, 3, 1, 1),
        (2, 3, 7, 6, 2, 3, 2, 1),
        (2, 4, 5, 7, 3, 1, 2, 0),
    ] {
        conv_case(n, cin, h, w, cout, k, s, p);
    }
}
#[test]
fn conv2d_rectangular_stride_padding() {
    let cfg = ConvCfg {
        stride: (2, 3),
        padding: (1, 2),
    };
    check_conv(&mut Rng::new(5), &[2, 2, 2, 3], &[1, 2, 6, 7], cfg);
}

#[test]
fn batch_norm_train_mode() {
    let mut rng = Rng::new(11);
    let (store, p) = bn_store(&mut rng, 3);
    let mut x = rng.tensor(&[3, 3, 4, 5], 2.0);
    x.data_mut().iter_mut().for_each(|v| *v += 0.7);
    check_gradients(
        &|t: &mut Tape, ps: &mut ParamStore, x| ops::batch_norm2d(t, ps, x, p, Mode::Train),
        &store,
        &x,
        H,
        TOL,
    );
}

#[test]
fn batch_norm_eval_mode() {
    let mut rng = Rng::new(12);
    let (store, p) = bn_store(&mut rng, 2);
    let x = rng.tensor(&[2, 2, 3, 3], 1.0);
    check_gradients(
        &|t: &mut Tape, ps: &mut ParamStore, x| ops::batch_norm2d(t, ps, x, p, Mode::Eval),
        &store,
        &x,
        H,
        TOL,
    );
}

#[test]
fn batch_norm_running_stats_follow_pytorch() {
    // momentum 0.1, biased variance for normalisation, unbiased variance for the running value.
    let mut rng = Rng::new(13);
    let (mut store, p) = bn_store(&mut rng, 1);
    let x = Tensor::from_vec(&[2, 1, 1, 2], vec![1.0, 2.0, 3.0, 6.0]);
    let (m0, v0) = (
        store.get(p.running_mean).data()[0],
        store.get(p.running_var).data()[0],
    );
    let mut tape = Tape::inference();
    let xv = tape.input(x);
    let _ = ops::batch_norm2d(&mut tape, &mut store, xv, p, Mode::Train);
    let mean = 3.0f32;
    let unbiased = (4.0 + 1.0 + 0.0 + 9.0) / 3.0;
    assert!((store.get(p.running_mean).data()[0] - (0.9 * m0 + 0.1 * mean)).abs() < 1e-6);
    assert!((store.get(p.running_var).data()[0] - (0.9 * v0 + 0.1 * unbiased)).abs() < 1e-6);
}

#[test]
fn relu_and_tanh() {
    let mut rng = Rng::new(3);
    let x = rng.tensor_away_from_zero(&[2, 3, 4, 4]);
    let store = ParamStore::new();
    check_gradients(&|t, _, x| ops::relu(t, x), &store, &x, H, TOL);
    check_gradients(&|t, _, x| ops::tanh(t, x), &store, &x, H, TOL);
}

/// Distinct values at least 0.05 apart, so a step of h = 0.01 never changes a window's winner.
fn distinct(rng: &mut Rng, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let mut idx: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        idx.swap(i, j);
    }
    Tensor::from_vec(shape, idx.iter().map(|&i| i as f32 * 0.05 - 2.0).collect())
}

#[test]
fn max_pool_3x3_stride2_pad1() {
    let mut rng = Rng::new(4);
    let x = distinct(&mut rng, &[2, 2, 7, 8]);
    check_gradients(
        &|t, _, x| ops::max_pool2d(t, x, 3, 2, 1),
        &ParamStore::new(),
        &x,
        H,
        TOL,
    );
}

#[test]
fn max_pool_ties_go_to_the_first_maximum() {
    // All equal: every window's gradient goes to its first (row-major) in-bounds element.
    let x = Tensor::full(&[1, 1, 4, 4], 1.0);
    let mut tape = Tape::new();
    let xv = tape.leaf(x);
    let xh = tape.share(&xv);
    let y = ops::max_pool2d(&mut tape, xh, 3, 2, 1);
    assert_eq!(tape.shape(&y), &[1, 1, 2, 2]);
    tape.backward(y, Tensor::full(&[1, 1, 2, 2], 1.0), &ParamStore::new());
    let g = tape.grad(&xv).unwrap().data().to_vec();
    // Windows start at (-1,-1), (-1,1), (1,-1), (1,1): first in-bounds elements (0,0), (0,1), (1,0), (1,1).
    let mut want = vec![0.0; 16];
    for i in [0, 1, 4, 5] {
        want[i] = 1.0;
    }
    assert_eq!(g, want);
}

#[test]
fn global_avg_pool_and_flatten() {
    let mut rng = Rng::new(6);
    let x = rng.tensor(&[2, 3, 3, 5], 1.0);
    check_gradients(
        &|t, _, x| ops::global_avg_pool(t, x),
        &ParamStore::new(),
        &x,
        H,
        TOL,
    );
    check_gradients(
        &|t, _, x| ops::flatten(t, x),
        &ParamStore::new(),
        &x,
        H,
        TOL,
    );
}

#[test]
fn linear_with_bias() {
    let mut rng = Rng::new(7);
    let mut store = ParamStore::new();
    let w = param(&mut store, "fc.weight", rng.tensor(&[3, 5], 0.5));
    let b = param(&mut store, "fc.bias", rng.tensor(&[3], 0.5));
    let x = rng.tensor(&[4, 5], 1.0);
    check_gradients(
        &|t: &mut Tape, ps: &mut ParamStore, x| ops::linear(t, ps, x, w, Some(b)),
        &store,
        &x,
        H,
        TOL,
    );
}

#[test]
fn add_sum_mean() {
    let mut rng = Rng::new(8);
    let x = rng.tensor(&[2, 3, 2, 2], 1.0);
    let store = ParamStore::new();
    // x + tanh(x): one value feeding two consumers.
    check_gradients(
        &|t, _, x| {
            let x2 = t.share(&x);
            let a = ops::tanh(t, x2);
            ops::add(t, a, x)
        },
        &store,
        &x,
        H,
        TOL,
    );
    check_gradients(&|t, _, x| ops::sum(t, x), &store, &x, H, TOL);
    check_gradients(&|t, _, x| ops::mean(t, x), &store, &x, H, TOL);
}

#[test]
fn dropout_train_matches_its_mask_and_eval_is_identity() {
    let mut rng = Rng::new(9);
    let x = rng.tensor(&[4, 64], 1.0);
    let store = ParamStore::new();
    // Same seed → same mask, so finite differences see a fixed linear map.
    check_gradients(
        &|t, _, x| ops::dropout(t, x, 0.3, Mode::Train, 42),
        &store,
        &x,
        H,
        TOL,
    );
    let mut tape = Tape::inference();
    let xv = tape.input(x.clone());
    let y = ops::dropout(&mut tape, xv, 0.3, Mode::Eval, 42);
    assert_eq!(tape.value(&y), &x);
    // The kept fraction is near 1 − p and survivors are scaled by 1/(1 − p).
    let mask = ops::dropout::dropout_mask(100_000, 0.3, 1);
    let kept = mask.iter().filter(|&&m| m).count() as f64 / 1e5;
    assert!((kept - 0.7).abs() < 0.01, "kept fraction {kept}");
    let mut tape = Tape::inference();
    let xv = tape.input(Tensor::full(&[1000], 1.0));
    let y = ops::dropout(&mut tape, xv, 0.5, Mode::Train, 3);
    assert!(tape
        .value(&y)
        .data()
        .iter()
        .all(|&v| v == 0.0 || (v - 2.0).abs() < 1e-6));
}

#[test]
fn residual_block_with_shared_value() {
    // conv → BN(train) → tanh → conv, plus the block's input through a second path: the input's
    // gradient is the sum of both contributions.
    let mut rng = Rng::new(10);
    let (mut store, bnp) = bn_store(&mut rng, 3);
    let w1 = param(&mut store, "c1.weight", rng.tensor(&[3, 3, 3, 3], 0.4));
    let w2 = param(&mut store, "c2.weight", rng.tensor(&[3, 3, 3, 3], 0.4));
    let x = rng.tensor(&[2, 3, 5, 5], 1.0);
    let cfg = ConvCfg::new(1, 1);
    check_gradients(
        &|t: &mut Tape, ps: &mut ParamStore, x| {
            let id = t.share(&x);
            let y = ops::conv2d(t, ps, x, w1, cfg);
            let y = ops::batch_norm2d(t, ps, y, bnp, Mode::Train);
            let y = ops::tanh(t, y);
            let y = ops::conv2d(t, ps, y, w2, cfg);
            ops::add(t, y, id)
        },
        &store,
        &x,
        H,
        TOL,
    );
}
