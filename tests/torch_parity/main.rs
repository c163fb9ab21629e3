//! Parity with PyTorch: each op, two torchvision BasicBlocks, and a ResNet34 + PoseNet training
//! step agree with the fixtures written by `tests/fixtures/make_fixtures.py`.
//!
//! Tolerance 1e-4, norm-wise relative (see `common::rel_err`), unless a test says otherwise.

mod common;
use common::{assert_close, fixture, formula, step_fixtures, CONV_CASES};
use lieposenet::model::{BasicBlock, PoseNet, PoseNetConfig};
use lieposenet::ops::{self, conv2d::ConvCfg, BatchNormParams, Mode};
use lieposenet::optim::Adam;
use lieposenet::{ParamStore, Tape, Tensor};
use lieposenet_kernels::{set_winograd_policy, WinogradPolicy};
use std::collections::HashMap;
use std::sync::OnceLock;

const TOL: f64 = 1e-4;
/// See the gradient comparison in `resnet34_posenet_training_step_matches_pytorch`.
const F64_FACTOR: f64 = 4.0;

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

/// [Σt, Σ|t|, t[idx_0..8]] as the fixture stores it.
fn summary(t: &Tensor) -> Vec<f64> {
    let d = t.data();
    let n = d.len();
    let mut s = vec![
        d.iter().map(|&v| v as f64).sum(),
        d.iter().map(|&v| (v as f64).abs()).sum(),
    ];
    s.extend((0..8).map(|k| d[k * (n - 1) / 7] as f64));
    s
}

/// Compares 10-number summaries: sums relative to Σ|t|, samples relative to max(|ref|, mean|t|).
fn check_summary(what: &str, ours: &[f64], torch: &Tensor, n: usize, tol: f64) {
    check_summary_tols(what, ours, torch, n, tol, tol)
}

/// As [`check_summary`], with separate tolerances for the two sums and for the samples.
fn check_summary_tols(
    what: &str,
    ours: &[f64],
    torch: &Tensor,
    n: usize,
    tol: f64,
    tol_samples: f64,
) {
    let r: Vec<f64> = torch.data().iter().map(|&v| v as f64).collect();
    let abs = r[1].max(1e-30);
    let mean_abs = abs / n as f64;
    if std::env::var("PARITY_REPORT").is_ok() {
        let e_sum = (ours[0] - r[0]).abs() / abs;
        let e_abs = (ours[1] - r[1]).abs() / abs;
        let e_s = (2..10)
            .map(|k| (ours[k] - r[k]).abs() / r[k].abs().max(mean_abs))
            .fold(0.0, f64::max);
        eprintln!("PARITY {what}: sum {e_sum:.1e} abs {e_abs:.1e} samples {e_s:.1e}");
    }
    // The report prints and then checks like any run: a report never turns a failure green.
    assert!(
        (ours[0] - r[0]).abs() <= tol * abs,
        "{what} sum: {} vs {}",
        ours[0],
        r[0]
    );
    assert!(
        (ours[1] - r[1]).abs() <= tol * abs,
        "{what} sum|.|: {} vs {}",
        ours[1],
        r[1]
    );
    for k in 2..10 {
        let scale = r[k].abs().max(mean_abs);
        assert!(
            (ours[k] - r[k]).abs() <= tol_samples * scale,
            "{what} sample {}: {} vs {}",
            k - 2,
            ours[k],
            r[k]
        );
    }
}

/// The ResNet34 step below with Winograd F(2×2,3×3) on the 3×3 stride-1 layers: its f32 error
/// per convolution is below the direct driver's (shorter sums: K = c_in per transformed
/// point), and the whole step stays within F64_FACTOR× PyTorch float32's distance from float64.
#[test]
fn resnet34_posenet_training_step_matches_pytorch() {
    resnet34_step(WinogradPolicy::F2);
}

/// The same step on the paths training uses by default (`auto`: F(4×4,3×3) where the cost
/// model picks it) and on the direct driver alone. On this fixture (2 images, so batch-norm over
/// as few as 8 values per channel in layer4) their larger per-op rounding — direct: 576-term f32
/// sums, F4: transform rounding, both measured in `kernels/tests` against f64 — can flip a ReLU
/// whose input is a few times PyTorch's rounding from 0, even on the seeds the margin rule
/// keeps: measured on the portable kernel, `auto` on seed 1613 flips the layer2.3 ReLU at 5.1×
/// PyTorch's RMS error (samples 2.7e-2 off, as `tie_flip.py 1613` predicts for that flip), while
/// on AVX-512 and AVX2 every seed stays within 3× PyTorch float32's deviation. An indexing or
/// formula bug moves them by O(1). So these runs are held to 1e-2 and 0.2.
#[test]
fn resnet34_step_on_direct_and_auto_paths_has_no_gross_error() {
    resnet34_step(WinogradPolicy::Auto);
    resnet34_step(WinogradPolicy::Off);
}

fn resnet34_step(policy: WinogradPolicy) {
    // The test binary's other cases do not depend on the policy (they pass under each); the
    // two ResNet34 cases take turns.
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    set_winograd_policy(policy);
    for case in step_fixtures() {
        resnet34_step_case(policy, &case);
    }
}

/// The fixtures' ResNet34 PoseNet (2048-wide head, 28 outputs) with the formula's weights, and
/// those weights by state-dict name in state-dict order. Built once per binary: a random
/// initialisation of its 21 M parameters and the formula for each, for the nine cases
/// (three seeds under three policies) to clone; the weights depend on neither.
fn formula_net() -> &'static (PoseNet, Vec<(String, Tensor)>) {
    static NET: OnceLock<(PoseNet, Vec<(String, Tensor)>)> = OnceLock::new();
    NET.get_or_init(|| {
        let mut net = common::posenet(lieposenet::model::Arch::ResNet34, 2048, 28, 0);
        let weights: Vec<(String, Tensor)> = net
            .state_dict()
            .into_iter()
            .enumerate()
            .map(|(j, (n, t))| {
                let w = formula(&n, t.shape(), j);
                (n, w)
            })
            .collect();
        net.load_all(&weights).unwrap();
        (net, weights)
    })
}

fn resnet34_step_case(policy: WinogradPolicy, case: &str) {
    let (t, m) = fixture(case);
    let names: Vec<&str> = m["names"].split(',').collect();
    let (formula_net, weights) = formula_net();
    let ours: Vec<&str> = weights.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        ours, names,
        "state-dict names and order must be torchvision's"
    );
    let mut net = formula_net.clone();
    for (n, w) in weights {
        check_summary(
            &format!("weights {n}"),
            &summary(w),
            &t[&format!("wsum.{n}")],
            w.len(),
            1e-6,
        );
    }

    // Forward in training mode, MSE loss, backward.
    let x = t["x"].clone();
    let target = &t["target"];
    let mut tape = Tape::new();
    let xv = tape.input(x);
    let out = net.forward(&mut tape, xv, Mode::Train, 0);
    let outv = tape.value(&out).clone();
    assert_close("out", &outv, &t["out"], TOL);
    let n = outv.len() as f64;
    let loss: f64 = outv
        .data()
        .iter()
        .zip(target.data())
        .map(|(&a, &b)| ((a - b) as f64).powi(2))
        .sum::<f64>()
        / n;
    let tl = t["loss"].data()[0] as f64;
    assert!((loss - tl).abs() <= TOL * tl, "loss {loss} vs {tl}");
    let seed: Vec<f32> = outv
        .data()
        .iter()
        .zip(target.data())
        .map(|(&a, &b)| (2.0 * (a as f64 - b as f64) / n) as f32)
        .collect();
    let grads = tape.backward(out, Tensor::from_vec(outv.shape(), seed), &net.params);

    // Gradients after backpropagating through 36 layers with batch statistics over 2 images:
    // two float32 implementations that sum in different orders differ by their rounding,
    // amplified by the network (a pre-activation within rounding of 0 flips a ReLU), so ours is
    // measured against PyTorch's float64 run of the same step (`resnet34_step_f64`), beside
    // PyTorch's own float32 run against it: ours may deviate from exact arithmetic at most
    // F64_FACTOR times as much as PyTorch float32 does, per kind of number (sum, sum of |g|,
    // sampled entries), worst case over all gradients.
    let (t64, _) = fixture(&format!("{case}_f64"));
    let dev = |ours: &[f64], r: &Tensor, n: usize| -> [f64; 3] {
        let r: Vec<f64> = r.data().iter().map(|&v| v as f64).collect();
        let abs = r[1].max(1e-30);
        [
            (ours[0] - r[0]).abs() / abs,
            (ours[1] - r[1]).abs() / abs,
            (2..10)
                .map(|k| (ours[k] - r[k]).abs() / (abs / n as f64))
                .fold(0.0, f64::max),
        ]
    };
    let (mut worst_ours, mut worst_torch) = ([0.0f64; 3], [0.0f64; 3]);
    let mut worst_at = [""; 3];
    for (id, p) in net.params.iter() {
        if !p.trainable {
            continue;
        }
        let g = grads.get(id).expect("gradient");
        let key = format!("gsum.{}", p.name);
        let torch32: Vec<f64> = t[&key].data().iter().map(|&v| v as f64).collect();
        let o = dev(&summary(g), &t64[&key], g.len());
        let q = dev(&torch32, &t64[&key], g.len());
        for k in 0..3 {
            if o[k] > worst_ours[k] {
                worst_ours[k] = o[k];
                worst_at[k] = &p.name;
            }
            worst_torch[k] = worst_torch[k].max(q[k]);
        }
    }
    eprintln!(
        "{case} {policy:?}: gradients vs float64 (sum, sum|g|, samples): ours {worst_ours:?} at {worst_at:?}, PyTorch float32 {worst_torch:?}"
    );
    let bound = |k: usize| match policy {
        WinogradPolicy::F2 => F64_FACTOR * worst_torch[k].max(1e-6),
        _ => [1e-2, 1e-2, 0.2][k],
    };
    for k in 0..3 {
        assert!(
            worst_ours[k] <= bound(k),
            "{case} {policy:?}: gradient deviation from float64 ({}) {:.2e} at {} is over {:.2e} (PyTorch float32: {:.2e})",
            ["sum", "sum|g|", "samples"][k],
            worst_ours[k],
            worst_at[k],
            bound(k),
            worst_torch[k]
        );
    }
    let mut compared = 0;
    for (_, p) in net.params.iter() {
        if p.trainable {
            compared += 1;
        } else {
            check_summary(
                &format!("running {}", p.name),
                &summary(&p.value),
                &t[&format!("after.{}", p.name)],
                p.value.len(),
                TOL,
            );
        }
    }
    assert_eq!(
        compared,
        names.iter().filter(|n| !n.contains("running")).count()
    );

    // One Adam step (lr 1e-4, wd 5e-4) on those gradients, by the update `Trainer::step` runs
    // (`train::update_network`). Its deltas (after − before, ~1e-4 against weights up to 1)
    // are checked, not the weights after, which would hide an error as large as the update.
    // Adam's first step is ≈ lr·sign(g), so a gradient entry within rounding of 0 moves its
    // weight by ±lr on either side: like the gradients, the deltas are measured against
    // PyTorch's float64 step beside PyTorch's own float32 one, on the F2 path.
    if policy != WinogradPolicy::F2 {
        return;
    }
    let before: Vec<(String, Vec<f32>)> = net
        .params
        .iter()
        .filter(|(_, p)| p.trainable)
        .map(|(_, p)| (p.name.clone(), p.value.data().to_vec()))
        .collect();
    let mut adam = Adam::default();
    adam.begin_step();
    lieposenet::run::update_network(&mut adam, &mut net.params, &grads, 1e-4, 5e-4).unwrap();
    let (mut worst_ours, mut worst_torch) = ([0.0f64; 3], [0.0f64; 3]);
    let mut worst_at = [String::new(), String::new(), String::new()];
    for (name, b) in &before {
        let after = net.params.by_name(name).unwrap();
        let delta = Tensor::from_vec(
            after.shape(),
            after.data().iter().zip(b).map(|(a, b)| a - b).collect(),
        );
        let key = format!("adamdelta.{name}");
        let torch32: Vec<f64> = t[&key].data().iter().map(|&v| v as f64).collect();
        let o = dev(&summary(&delta), &t64[&key], delta.len());
        let q = dev(&torch32, &t64[&key], delta.len());
        for k in 0..3 {
            if o[k] > worst_ours[k] {
                worst_ours[k] = o[k];
                worst_at[k] = name.clone();
            }
            worst_torch[k] = worst_torch[k].max(q[k]);
        }
    }
    eprintln!(
        "{case}: Adam deltas vs float64 (sum, sum|d|, samples): ours {worst_ours:?} at {worst_at:?}, PyTorch float32 {worst_torch:?}"
    );
    for k in 0..3 {
        let bound = F64_FACTOR * worst_torch[k].max(1e-6);
        assert!(
            worst_ours[k] <= bound,
            "{case}: Adam delta deviation from float64 ({}) {:.2e} at {} is over {bound:.2e} (PyTorch float32: {:.2e})",
            ["sum", "sum|d|", "samples"][k],
            worst_ours[k],
            worst_at[k],
            worst_torch[k]
        );
    }
    assert_eq!(before.len(), compared);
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
