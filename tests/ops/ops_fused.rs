//! The fused batch-norm ops equal the unfused chains they replace — values, input and residual
//! gradients, parameter gradients and running statistics — in training and evaluation mode;
//! and the inference fold (batch-norm inside the convolution's weights) equals conv → BN(eval).
//! The unfused ops themselves are finite-difference checked in `ops_gradcheck.rs`.

use crate::common::{assert_close, bn_store, param, Rng};
use lieposenet::ops::{self, conv2d::ConvCfg, BatchNormParams, Mode};
use lieposenet::{ParamStore, Tape, Tensor};

/// Non-trivial running variances (1 + U(±0.5)), as after training.
fn trained_running_var(rng: &mut Rng, store: &mut ParamStore, p: &BatchNormParams, c: usize) {
    *store.get_mut(p.running_var) = {
        let mut v = rng.tensor(&[c], 0.5);
        v.data_mut().iter_mut().for_each(|x| *x += 1.0);
        v
    };
}

struct Out {
    y: Tensor,
    dx: Tensor,
    dr: Option<Tensor>,
    dgamma: Tensor,
    dbeta: Tensor,
    running: (Tensor, Tensor),
}

fn run(
    fused: bool,
    store: &ParamStore,
    p: BatchNormParams,
    x: &Tensor,
    r: Option<&Tensor>,
    seed: &Tensor,
    mode: Mode,
) -> Out {
    let mut ps = store.clone();
    let mut t = Tape::new();
    let xv = t.leaf(x.clone());
    let xs = t.share(&xv);
    let rv = r.map(|r| t.leaf(r.clone()));
    let rs = rv.as_ref().map(|v| t.share(v));
    let y = if fused {
        match rs {
            Some(rs) => ops::batch_norm_add_relu(&mut t, &mut ps, xs, rs, p, mode),
            None => ops::batch_norm_relu(&mut t, &mut ps, xs, p, mode),
        }
    } else {
        let b = ops::batch_norm2d(&mut t, &mut ps, xs, p, mode);
        let b = match rs {
            Some(rs) => ops::add(&mut t, b, rs),
            None => b,
        };
        ops::relu(&mut t, b)
    };
    let yv = t.value(&y).clone();
    let g = t.backward(y, seed.clone(), &ps);
    Out {
        y: yv,
        dx: t.grad(&xv).expect("dx").clone(),
        dr: rv.as_ref().map(|v| t.grad(v).expect("dr").clone()),
        dgamma: g.get(p.weight).expect("dgamma").clone(),
        dbeta: g.get(p.bias).expect("dbeta").clone(),
        running: (
            ps.get(p.running_mean).clone(),
            ps.get(p.running_var).clone(),
        ),
    }
}

fn compare(shape: &[usize], residual: bool, mode: Mode, seed: u64) {
    let mut rng = Rng::new(seed);
    let (store, p) = bn_store(&mut rng, shape[1]);
    let mut x = rng.tensor(shape, 2.0);
    x.data_mut().iter_mut().for_each(|v| *v += 0.3);
    let r = residual.then(|| rng.tensor(shape, 1.0));
    let dy = rng.tensor(shape, 1.0);
    let a = run(true, &store, p, &x, r.as_ref(), &dy, mode);
    let b = run(false, &store, p, &x, r.as_ref(), &dy, mode);
    let what = format!("{shape:?} residual={residual} {mode:?}");
    assert_close(&format!("{what} y"), &a.y, &b.y, 1e-6);
    assert_close(&format!("{what} dx"), &a.dx, &b.dx, 1e-5);
    assert_close(&format!("{what} dgamma"), &a.dgamma, &b.dgamma, 1e-5);
    assert_close(&format!("{what} dbeta"), &a.dbeta, &b.dbeta, 1e-5);
    if let (Some(ar), Some(br)) = (&a.dr, &b.dr) {
        assert_close(&format!("{what} dresidual"), ar, br, 0.0);
    }
    assert_close(
        &format!("{what} running mean"),
        &a.running.0,
        &b.running.0,
        1e-6,
    );
    assert_close(
        &format!("{what} running var"),
        &a.running.1,
        &b.running.1,
        1e-6,
    );
}

#[test]
fn fused_bn_relu_equals_the_chain() {
    for (i, shape) in [[2, 3, 4, 5], [3, 5, 7, 3], [1, 2, 33, 40], [4, 16, 9, 11]]
        .iter()
        .enumerate()
    {
        for mode in [Mode::Train, Mode::Eval] {
            compare(shape, false, mode, 100 + i as u64);
            compare(shape, true, mode, 200 + i as u64);
        }
    }
}

#[test]
fn folded_inference_equals_conv_then_bn_eval() {
    let mut rng = Rng::new(7);
    for (c_in, c_out, k, s, pad, res, relu) in [
        (3, 8, 7, 2, 3, false, true),
        (8, 8, 3, 1, 1, true, true),
        (8, 16, 3, 2, 1, false, true),
        (8, 16, 1, 2, 0, false, false),
    ] {
        let (mut store, p) = bn_store(&mut rng, c_out);
        trained_running_var(&mut rng, &mut store, &p, c_out);
        let w = param(
            &mut store,
            "conv.weight",
            rng.tensor(&[c_out, c_in, k, k], 0.3),
        );
        let cfg = ConvCfg::new(s, pad);
        let x = rng.tensor(&[2, c_in, 13, 11], 1.0);
        let (oh, ow) = ((13 + 2 * pad - k) / s + 1, (11 + 2 * pad - k) / s + 1);
        let r = rng.tensor(&[2, c_out, oh, ow], 1.0);
        let mut t = Tape::inference();
        let xv = t.input(x.clone());
        let rv = res.then(|| t.input(r.clone()));
        let y = ops::conv_bn_eval(&mut t, &store, xv, ops::ConvBn { w, cfg, bn: p }, rv, relu);
        let fused = t.value(&y).clone();
        let mut ps = store.clone();
        let mut t = Tape::inference();
        let xv = t.input(x.clone());
        let y = ops::conv2d(&mut t, &ps, xv, w, cfg);
        let mut y = ops::batch_norm2d(&mut t, &mut ps, y, p, Mode::Eval);
        if res {
            let rv = t.input(r.clone());
            y = ops::add(&mut t, y, rv);
        }
        if relu {
            y = ops::relu(&mut t, y);
        }
        let chain = t.value(&y).clone();
        assert_close(&format!("fold k{k} s{s}"), &fused, &chain, 1e-5);
    }
}

/// The inference stem (pool before the folded bias and ReLU) equals conv → batch-norm (eval)
/// → ReLU → max-pool, the training graph's order, on a plane with negative and tied values.
#[test]
fn folded_stem_pools_before_bias_and_relu() {
    let mut rng = Rng::new(11);
    let (c_in, c_out) = (3, 8);
    let (mut store, p) = bn_store(&mut rng, c_out);
    trained_running_var(&mut rng, &mut store, &p, c_out);
    let w = param(
        &mut store,
        "conv.weight",
        rng.tensor(&[c_out, c_in, 7, 7], 0.3),
    );
    let cfg = ConvCfg::new(2, 3);
    let x = rng.tensor(&[2, c_in, 30, 37], 1.0);
    let mut t = Tape::inference();
    let xv = t.input(x.clone());
    let conv_bn = ops::ConvBn { w, cfg, bn: p };
    let y = ops::conv_bn_relu_maxpool_eval(&mut t, &store, xv, conv_bn, (3, 2, 1));
    let fused = t.value(&y).clone();
    let mut ps = store.clone();
    let mut t = Tape::inference();
    let xv = t.input(x);
    let y = ops::conv2d(&mut t, &ps, xv, w, cfg);
    let y = ops::batch_norm2d(&mut t, &mut ps, y, p, Mode::Eval);
    let y = ops::relu(&mut t, y);
    let y = ops::max_pool2d(&mut t, y, 3, 2, 1);
    let chain = t.value(&y).clone();
    assert_eq!(fused.shape(), &[2, c_out, 8, 10]);
    // Some outputs are clipped by the ReLU, some are not: both branches are compared.
    assert!(chain.data().contains(&0.0) && chain.data().iter().any(|&v| v > 0.0));
    assert_close("stem fold + pool", &fused, &chain, 1e-5);
}
