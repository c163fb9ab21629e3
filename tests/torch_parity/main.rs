//! Parity with PyTorch: each op and two torchvision BasicBlocks agree with the fixtures written
//! by `tests/fixtures/make_fixtures.py` (here); a ResNet34 + PoseNet training step under the MSE,
//! lie-full and logq losses agrees with PyTorch's float64 run of it on every convolution policy,
//! tensor by tensor (`step`, fixtures by `tests/fixtures/make_parity_fixtures.py`).
//!
//! Tolerance here 1e-4, norm-wise relative (see `common::rel_err`).

#[path = "../common/mod.rs"]
mod common;
mod error_model;
mod reference;
mod step;

use common::{assert_close, fixture, CONV_CASES};
use lieposenet::model::{BasicBlock, PoseNet, PoseNetConfig};
use lieposenet::ops::{self, conv2d::ConvCfg, BatchNormParams, Mode};
use lieposenet::{ParamStore, Tape, Tensor};
use std::collections::HashMap;

const TOL: f64 = 1e-4;

/// Runs `build` forward on `x`, then backward with `dy`; returns y, dx and the parameter grads.
fn run(
    store: &mut ParamStore,
    x: &Tensor,
    dy: &Tensor,
    build: &dyn Fn(&mut Tape, &mut ParamStore, lieposenet::Var) -> lieposenet::Var,
) -> (Tensor, Tensor, lieposenet::Gradients) {
    let mut tape = Tape::new();
    let xv = tape.leaf(x.clone());
    let xs = tape.share(&xv);
    let y = build(&mut tape, store, xs);
    let yv = tape.value(&y).clone();
    let g = tape.backward(y, dy.clone(), store);
    let dx = tape.grad(&xv).cloned().expect("input gradient");
    (yv, dx, g)
}

fn meta_usize(m: &HashMap<String, String>, k: &str) -> usize {
    m[k].parse().unwrap()
}

#[test]
fn conv2d_matches_pytorch() {
    for case in CONV_CASES {
        let (t, m) = fixture(case);
        let mut store = ParamStore::new();
        let w = store.add("w", t["w"].clone(), true);
        let cfg = ConvCfg::new(meta_usize(&m, "stride"), meta_usize(&m, "padding"));
        let (y, dx, g) = run(&mut store, &t["x"], &t["dy"], &|tp, ps, x| {
            ops::conv2d(tp, ps, x, w, cfg)
        });
        assert_close(&format!("{case} y"), &y, &t["y"], TOL);
        assert_close(&format!("{case} dx"), &dx, &t["dx"], TOL);
        assert_close(&format!("{case} dw"), g.get(w).unwrap(), &t["dw"], TOL);
    }
}

#[test]
fn batch_norm_matches_pytorch() {
    for (case, mode) in [
        ("batchnorm2d_train", Mode::Train),
        ("batchnorm2d_eval", Mode::Eval),
    ] {
        let (t, _) = fixture(case);
        let mut store = ParamStore::new();
        let p = BatchNormParams {
            weight: store.add("weight", t["weight"].clone(), true),
            bias: store.add("bias", t["bias"].clone(), true),
            running_mean: store.add("running_mean", t["running_mean"].clone(), false),
            running_var: store.add("running_var", t["running_var"].clone(), false),
            momentum: 0.1,
            eps: 1e-5,
        };
        let (y, dx, g) = run(&mut store, &t["x"], &t["dy"], &|tp, ps, x| {
            ops::batch_norm2d(tp, ps, x, p, mode)
        });
        assert_close(&format!("{case} y"), &y, &t["y"], TOL);
        assert_close(&format!("{case} dx"), &dx, &t["dx"], TOL);
        assert_close(
            &format!("{case} dweight"),
            g.get(p.weight).unwrap(),
            &t["dweight"],
            TOL,
        );
        assert_close(
            &format!("{case} dbias"),
            g.get(p.bias).unwrap(),
            &t["dbias"],
            TOL,
        );
        if mode == Mode::Train {
            assert_close(
                "running_mean",
                store.get(p.running_mean),
                &t["running_mean_after"],
                TOL,
            );
            assert_close(
                "running_var",
                store.get(p.running_var),
                &t["running_var_after"],
                TOL,
            );
        }
    }
}

#[test]
fn elementwise_pooling_and_linear_match_pytorch() {
    type B = &'static dyn Fn(&mut Tape, &mut ParamStore, lieposenet::Var) -> lieposenet::Var;
    let cases: [(&str, B); 5] = [
        ("relu", &|t, _, x| ops::relu(t, x)),
        ("tanh", &|t, _, x| ops::tanh(t, x)),
        ("maxpool_k3s2p1", &|t, _, x| ops::max_pool2d(t, x, 3, 2, 1)),
        ("maxpool_k3s2p1_noties", &|t, _, x| {
            ops::max_pool2d(t, x, 3, 2, 1)
        }),
        ("avgpool_global", &|t, _, x| ops::global_avg_pool(t, x)),
    ];
    for (case, build) in cases {
        let (t, _) = fixture(case);
        let mut store = ParamStore::new();
        let (y, dx, _) = run(&mut store, &t["x"], &t["dy"], build);
        assert_close(&format!("{case} y"), &y, &t["y"], TOL);
        // Max-pool with ties: the gradient lands exactly where PyTorch puts it.
        assert_close(&format!("{case} dx"), &dx, &t["dx"], TOL);
    }
    let (t, _) = fixture("linear");
    let mut store = ParamStore::new();
    let w = store.add("w", t["w"].clone(), true);
    let b = store.add("b", t["b"].clone(), true);
    let (y, dx, g) = run(&mut store, &t["x"], &t["dy"], &|tp, ps, x| {
        ops::linear(tp, ps, x, w, Some(b))
    });
    assert_close("linear y", &y, &t["y"], TOL);
    assert_close("linear dx", &dx, &t["dx"], TOL);
    assert_close("linear dw", g.get(w).unwrap(), &t["dw"], TOL);
    assert_close("linear db", g.get(b).unwrap(), &t["db"], TOL);
}

#[test]
fn basic_blocks_match_torchvision() {
    for case in [
        "basicblock_downsample",
        "basicblock_identity",
        "basicblock_eval",
    ] {
        let (t, m) = fixture(case);
        let (cin, cout, stride) = (
            meta_usize(&m, "inplanes"),
            meta_usize(&m, "planes"),
            meta_usize(&m, "stride"),
        );
        let mode = if m["mode"] == "train" {
            Mode::Train
        } else {
            Mode::Eval
        };
        let mut store = ParamStore::new();
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0);
        let blk = BasicBlock::new(&mut store, "blk", cin, cout, stride, &mut rng);
        let named: Vec<(String, Tensor)> = t
            .iter()
            .filter_map(|(k, v)| {
                k.strip_prefix("param.")
                    .map(|n| (format!("blk.{n}"), v.clone()))
            })
            .collect();
        let unused = store
            .load_named(&named, &|_| false)
            .expect("all block tensors");
        assert!(unused.is_empty(), "{unused:?}");
        let (y, dx, g) = run(&mut store, &t["x"], &t["dy"], &|tp, ps, x| {
            blk.forward(tp, ps, x, mode)
        });
        assert_close(&format!("{case} y"), &y, &t["y"], TOL);
        assert_close(&format!("{case} dx"), &dx, &t["dx"], TOL);
        let mut n_grads = 0;
        for (k, v) in &t {
            if let Some(n) = k.strip_prefix("grad.") {
                let ours = g.by_name(&store, &format!("blk.{n}")).unwrap();
                assert_close(&format!("{case} grad {n}"), ours, v, TOL);
                n_grads += 1;
            }
            if let Some(n) = k.strip_prefix("after.") {
                let ours = store.by_name(&format!("blk.{n}")).unwrap();
                assert_close(&format!("{case} running {n}"), ours, v, TOL);
            }
        }
        assert!(n_grads >= 6, "{case}: only {n_grads} gradients compared");
    }
}

#[test]
fn torchvision_pth_file_loads_and_gives_pytorch_output() {
    // A torch.save of torchvision resnet34's conv1, bn1 and layer1 tensors (randomised BN
    // statistics), read by our own zip + pickle parser, then stem + layer1 in eval mode.
    let dir = format!("{}/tests/fixtures/pth", env!("CARGO_MANIFEST_DIR"));
    let sd = lieposenet::io::load_pth(std::path::Path::new(&format!(
        "{dir}/resnet34_stem_layer1.pth"
    )))
    .expect("load .pth");
    let cfg = PoseNetConfig {
        arch: lieposenet::model::Arch::ResNet34,
        ..Default::default()
    };
    let mut net = PoseNet::new(&cfg, 0).unwrap();
    let tensors: Vec<(String, Tensor)> = sd
        .into_iter()
        .filter(|(n, _)| !n.ends_with("num_batches_tracked"))
        .collect();
    assert!(tensors.len() > 30, "{} tensors", tensors.len());
    let unused = net
        .params
        .load_named(&tensors, &|n: &str| {
            !(n.starts_with("conv1.") || n.starts_with("bn1.") || n.starts_with("layer1."))
        })
        .expect("every stem and layer1 tensor present");
    assert!(unused.is_empty(), "{unused:?}");
    let (t, _) = {
        let bytes = std::fs::read(format!("{dir}/resnet34_stem_layer1_io.safetensors")).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let get = |k: &str| {
            let v = st.tensor(k).unwrap();
            let d: Vec<f32> = v
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            Tensor::from_vec(v.shape(), d)
        };
        ((get("x"), get("y")), ())
    };
    let (x, y) = t;
    let mut tape = Tape::inference();
    let xv = tape.input(x);
    let out = net
        .backbone
        .forward_stages(&mut tape, &mut net.params, xv, Mode::Eval, 1);
    assert_close("stem+layer1 from .pth", tape.value(&out), &y, TOL);
}

/// The MSE step of the earlier summary test, on the first three inputs whose ReLU and max-pool
/// decisions all clear PyTorch's own rounding by 3.5× (the generator's `PARITY_MARGIN`), and
/// the one of seeds 1–600 that clears it by most (7.9×, for F4); see `step`.
#[test]
fn resnet34_mse_step_matches_pytorch_float64_on_every_policy() {
    step::check(&[
        "parity_mse_s2",
        "parity_mse_s8",
        "parity_mse_s13",
        "parity_mse_s193",
    ]);
}

/// lie-full (paper eqs. 10–12, with a per-component variance floor `loss.base`), PyTorch's
/// loss written from the formulas with autograd through acos, the SE(3) log and the Cholesky
/// factor: value, output gradient, `loss.base`'s gradient and every network gradient.
#[test]
fn resnet34_lie_full_step_matches_pytorch_float64_on_every_policy() {
    step::check(&["parity_liefull_s13"]);
}

/// logq (paper eq. 7, MapNet's learned weights `loss.s_t`, `loss.s_r`; 6 outputs).
#[test]
fn resnet34_logq_step_matches_pytorch_float64_on_every_policy() {
    step::check(&["parity_logq_s8"]);
}
