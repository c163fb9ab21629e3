//! One ResNet34 + PoseNet training step (train-mode forward, loss, backward, one Adam step) on
//! every convolution policy a user can pick (`auto`, `off` = direct, `f2`, `f4`), against
//! PyTorch's float64 run of the same step (`tests/fixtures/make_parity_fixtures.py`).
//!
//! Compared, per case and policy, each as a whole tensor against the float64 one: the network
//! output; the loss value; the loss gradient at the output; every BN running mean and variance
//! after the forward; every parameter's gradient, the loss's own parameters (`loss.base`;
//! `loss.s_t`, `loss.s_r`) included; and every parameter's Adam delta (after − before). Measures:
//! RMS relative error `‖ours − ref‖₂ / ‖ref‖₂` and max relative error
//! `max|ours − ref| / max|ref|`. Tensors of more than 10 000 entries (the convolutions past the
//! stem but `layer2.0.downsample.0`, fc.weight, pose_head.weight) are held by a 64-projection
//! sketch instead (`reference::sketch`): their RMS error only, estimated to ~9%.
//!
//! Bounds ([`bounds`]): [`FACTOR`] × PyTorch float32's own error on that tensor (never below
//! [`FLOOR`]), computed by the generator from the full tensors, and on top of that:
//! - on the stages that run Winograd F(4×4) (policy `f4`, and `auto` where it picks it), × our
//!   conv error over PyTorch float32's on that stage's shape (`error_model`; 8–18× for F4);
//! - the loss value and the loss parameters' gradients, functions of the output alone: at
//!   least what the output's own allowed error moves them to first order (a single scalar's
//!   PyTorch deviation is one draw: logq's `loss.s_t` gradient cancels to 0.027);
//! - Adam's first step is ≈ −lr·sign(g + wd·w): on the small tensors, the entries where float32
//!   gradient error can move the float64 delta by over 1e-5·lr (`dm.*`) are left out and held to
//!   `|delta| ≤ lr`; on sketched ones, a number of flipped entries is allowed (expected count
//!   from PyTorch's gradient error, scaled by ours, + 3σ + [`MIN_FLIPS`]).
//!
//! F4 is held only on inputs whose every decision clears [`F4_MARGIN`].
use crate::common::{formula, posenet, Rng};
use crate::reference::{measure, Fixture, Measure};
use lieposenet::loss::PoseLoss;
use lieposenet::model::{Arch, PoseNet};
use lieposenet::ops::Mode;
use lieposenet::optim::Adam;
use lieposenet::pose::Pose;
use lieposenet::{Tape, Tensor};
use lieposenet_kernels::{set_winograd_policy, WinogradPolicy};
use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

/// Ours may deviate from float64 at most this many times as much as PyTorch float32 does.
pub const FACTOR: f64 = 4.0;
/// The smallest error a bound is scaled from: the reference stored as f32 and our f32 results
/// are each rounded by up to 2⁻²⁴ relative, so an exact engine shows up to ~2⁻²³.
pub const FLOOR: f64 = 2.4e-7;
pub const POLICIES: [WinogradPolicy; 4] = [
    WinogradPolicy::Auto,
    WinogradPolicy::Off,
    WinogradPolicy::F2,
    WinogradPolicy::F4,
];
/// F4 is held on the cases whose every ReLU and max-pool decision clears PyTorch's own RMS
/// rounding by this factor (metadata `tie_margin`): its forward error reaches 4–6× PyTorch's at
/// the output, so at the generator's 3.5× a decision can flip under F4, and does on seed 8
/// (layer3.1's gradients move by 1e-2, a flipped ReLU's signature; `tie_flip.py`).
pub const F4_MARGIN: f64 = 5.0;
const LR: f64 = 1e-4;
const WD: f64 = 5e-4;

/// A network and its weights by state-dict name, in state-dict order.
type Named = (PoseNet, Vec<(String, Tensor)>);

/// The fixtures' PoseNet (2048-wide head, `outputs` outputs) with the formula's weights, and
/// those weights by state-dict name in state-dict order; built once per head size.
fn formula_net(outputs: usize) -> Named {
    static NETS: OnceLock<Mutex<HashMap<usize, Named>>> = OnceLock::new();
    let mut nets = NETS.get_or_init(Default::default).lock().unwrap();
    nets.entry(outputs)
        .or_insert_with(|| {
            let mut net = posenet(Arch::ResNet34, 2048, outputs, 0);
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
        .clone()
}

/// The case's loss with the fixture's initial parameter values; None for plain MSE.
fn pose_loss(fx: &Fixture) -> Option<Box<dyn PoseLoss>> {
    let name = fx.meta["loss"].as_str();
    if name == "mse" {
        return None;
    }
    let mut loss = lieposenet::loss::build(name).unwrap();
    let init: HashMap<String, Vec<f32>> = serde_json::from_str(&fx.meta["loss_params"]).unwrap();
    assert_eq!(
        init.len(),
        loss.params().len(),
        "{}: loss parameters",
        fx.case
    );
    for p in loss.params_mut() {
        p.value = init[&p.name].clone();
    }
    Some(loss)
}

/// Every tensor's measure for one case on one policy (the policy must be set).
pub fn run_case(fx: &Fixture) -> Vec<Measure> {
    let k: usize = fx.meta["outputs"].parse().unwrap();
    let seed: u64 = fx.meta["seed"].parse().unwrap();
    let (mut net, weights) = formula_net(k);
    let mut loss = pose_loss(fx);
    let names: Vec<&str> = fx.meta["names"].split(',').collect();
    let ours: Vec<String> = weights
        .iter()
        .map(|(n, _)| n.clone())
        .chain(
            loss.iter()
                .flat_map(|l| l.params().iter().map(|p| p.name.clone())),
        )
        .collect();
    assert_eq!(
        ours, names,
        "{}: names and order must be PyTorch's",
        fx.case
    );
    let index: HashMap<&str, usize> = names.iter().enumerate().map(|(j, &n)| (n, j)).collect();
    let mut m = Vec::new();

    let mut rng = Rng::new(seed);
    let x = Tensor::from_vec(
        &[2, 3, 64, 64],
        (0..2 * 3 * 64 * 64).map(|_| rng.uniform()).collect(),
    );
    let target = fx.req("target");
    let mut tape = Tape::new();
    let xv = tape.input(x);
    let out = net.forward(&mut tape, xv, Mode::Train, 0);
    let outv = tape.value(&out).data().to_vec();
    m.push(measure(fx, "out", "", 0, &outv));

    let poses: Vec<Pose> = target
        .chunks_exact(7)
        .map(|p| Pose {
            t: [p[0], p[1], p[2]],
            q: [p[3], p[4], p[5], p[6]],
        })
        .collect();
    let (value, d_out, d_params) = loss_and_grad(loss.as_deref(), &outv, target, &poses);
    let l64 = fx.req("loss64")[0];
    let j = norm(&d_out) / l64.abs();
    m.push(Measure {
        what: "loss".into(),
        rms: (value - l64).abs() / l64.abs(),
        max: None,
        torch_rms: fx.req("lossn")[0],
        torch_max: 0.0,
        masked: 0,
        over_lr: 0,
        flips: None,
        jac: Some((j, j)),
    });
    m.push(measure(fx, "dout", "", 0, &d_out));
    let grads = tape.backward(out, Tensor::from_vec(&[2, k], d_out), &net.params);

    let mut before = Vec::new();
    for (id, p) in net.params.iter() {
        let j = index[p.name.as_str()];
        if p.trainable {
            let g = grads.get(id).expect("gradient");
            m.push(measure(fx, "g", &p.name, j, g.data()));
            before.push((p.name.clone(), j, p.value.data().to_vec()));
        } else {
            m.push(measure(fx, "after", &p.name, j, p.value.data()));
        }
    }
    if let Some(l) = &loss {
        let jac = loss_param_jacobian(&**l, &outv, &poses);
        for ((p, g), jp) in l.params().iter().zip(&d_params).zip(jac) {
            let mut me = measure(fx, "g", &p.name, index[p.name.as_str()], g);
            let n = fx.req(&format!("gn.{}", p.name));
            let rows: Vec<f64> = jp.iter().map(|r| norm(r)).collect();
            me.jac = Some((
                norm(&rows) / n[0],
                rows.iter().fold(0.0, |a: f64, &b| a.max(b)) / n[1],
            ));
            m.push(me);
        }
    }

    // The Adam step as `Trainer::step` runs it: the network, then the loss parameters in their
    // own group with the same lr and decay.
    let mut adam = Adam::default();
    adam.begin_step();
    lieposenet::run::update_network(&mut adam, &mut net.params, &grads, LR, WD).unwrap();
    for (name, j, b) in &before {
        let a = net.params.by_name(name).unwrap().data();
        let delta: Vec<f32> = a.iter().zip(b).map(|(a, b)| a - b).collect();
        m.push(delta_measure(fx, name, *j, &delta));
    }
    if let Some(l) = &mut loss {
        for (p, g) in l.params_mut().iter_mut().zip(&d_params) {
            let b = p.value.clone();
            adam.update(&p.name, &mut p.value, g, LR, WD);
            let delta: Vec<f32> = p.value.iter().zip(&b).map(|(a, b)| a - b).collect();
            m.push(delta_measure(fx, &p.name, index[p.name.as_str()], &delta));
        }
    }
    m
}

/// The loss (MSE when `loss` is None), its gradient at the output and its parameters'.
fn loss_and_grad(
    loss: Option<&dyn PoseLoss>,
    outv: &[f32],
    target: &[f64],
    poses: &[Pose],
) -> (f64, Vec<f32>, Vec<Vec<f32>>) {
    match loss {
        None => {
            let n = outv.len() as f64;
            let r: Vec<f64> = outv
                .iter()
                .zip(target)
                .map(|(&a, &b)| a as f64 - b)
                .collect();
            let v = r.iter().map(|d| d * d).sum::<f64>() / n;
            (v, r.iter().map(|d| (2.0 * d / n) as f32).collect(), vec![])
        }
        Some(l) => {
            let mut d_out = vec![0.0f32; outv.len()];
            let mut d_params: Vec<Vec<f32>> = l
                .params()
                .iter()
                .map(|p| vec![0.0; p.value.len()])
                .collect();
            let v = l.value_and_grad(outv, poses, &mut d_out, &mut d_params);
            (v, d_out, d_params)
        }
    }
}

fn norm<T: Copy + Into<f64>>(v: &[T]) -> f64 {
    v.iter().map(|&x| x.into().powi(2)).sum::<f64>().sqrt()
}

/// ∂(each loss parameter's gradient)/∂(network output), by central differences of the f64
/// loss: `[param][entry][output]`.
fn loss_param_jacobian(l: &dyn PoseLoss, out: &[f32], poses: &[Pose]) -> Vec<Vec<Vec<f64>>> {
    let p64: Vec<Vec<f64>> = l
        .params()
        .iter()
        .map(|p| p.value.iter().map(|&v| v as f64).collect())
        .collect();
    let eval = |o: &[f64]| {
        let mut d = vec![0.0; o.len()];
        let mut dp: Vec<Vec<f64>> = p64.iter().map(|p| vec![0.0; p.len()]).collect();
        l.value_and_grad_f64(o, &p64, poses, &mut d, &mut dp);
        dp
    };
    let o: Vec<f64> = out.iter().map(|&v| v as f64).collect();
    let mut jac: Vec<Vec<Vec<f64>>> = p64
        .iter()
        .map(|p| vec![vec![0.0; o.len()]; p.len()])
        .collect();
    for i in 0..o.len() {
        let h = 1e-6 * o[i].abs().max(1.0);
        let (mut a, mut b) = (o.clone(), o.clone());
        a[i] += h;
        b[i] -= h;
        let (ga, gb) = (eval(&a), eval(&b));
        for (p, jp) in jac.iter_mut().enumerate() {
            for (k, row) in jp.iter_mut().enumerate() {
                row[i] = (ga[p][k] - gb[p][k]) / (2.0 * h);
            }
        }
    }
    jac
}

/// The Adam delta's measure; the left-out entries (`dm.*`) must still be steps of at most lr
/// (Adam's first step is `lr·m̂/(√v̂ + ε)`, `|m̂| = √v̂`), plus the weight's own f32 rounding:
/// those over it are counted in `over_lr`.
fn delta_measure(fx: &Fixture, name: &str, j: usize, delta: &[f32]) -> Measure {
    let over = fx.get(&format!("dm.{name}")).map_or(0, |mask| {
        mask.iter()
            .filter(|&&i| (delta[i as usize] as f64).abs() > LR * 1.01)
            .count()
    });
    let mut m = measure(fx, "d", name, j, delta);
    m.over_lr = over;
    m
}

/// Flips allowed in a sketched Adam delta beyond the expected count (see [`bounds`]).
pub const MIN_FLIPS: f64 = 2.0;

/// `(rms, max)` bounds of one measure: [`FACTOR`] × `r` × PyTorch float32's error (at least
/// [`FLOOR`]), `r` the policy's measured error ratio over the direct driver on the stages
/// behind the tensor; for a function of the output alone, at least what the output's allowed
/// error `out_err` (‖Δout‖₂) moves it to first order; for a sketched Adam delta, plus `n`
/// flips of 2·lr each: `λ` = the flips expected of PyTorch's gradient error (generator) times
/// `gr` = our gradient's RMS error over PyTorch's on the tensor (the entries within an error
/// of 0 grow in proportion), `n = max(λ + 3√λ, FACTOR·PyTorch's own flips) + MIN_FLIPS`.
pub fn bounds(m: &Measure, r: f64, out_err: f64, gr: f64) -> (f64, f64) {
    let mut br = FACTOR * r * m.torch_rms.max(FLOOR);
    let mut bm = FACTOR * r * m.torch_max.max(FLOOR);
    if let Some((jr, jm)) = m.jac {
        br = br.max(jr * out_err);
        bm = bm.max(jm * out_err);
    }
    if let Some((torch_flips, lam, norm)) = m.flips {
        let l = lam * gr;
        let n = (l + 3.0 * l.sqrt()).max(FACTOR * torch_flips) + MIN_FLIPS;
        let f = 2.0 * LR * n.sqrt() / norm;
        br = (br * br + f * f).sqrt();
    }
    (br, bm)
}

/// The error ratio that applies to a measure: the worst stage in front of a running statistic
/// (forward only), the worst of all for everything else (the backward pass crosses every stage).
fn stage_ratio(what: &str, ratios: &[f64; 4]) -> f64 {
    let upto = match what.strip_prefix("after.layer") {
        Some(rest) => rest[..1].parse::<usize>().unwrap(),
        None if what.starts_with("after.") => 0,
        None => 4,
    };
    ratios[..upto].iter().fold(1.0, |a, &b| a.max(b))
}

/// Runs `cases` on every policy; prints each policy's worst tensors and fails listing every
/// measure over its bound.
pub fn check(cases: &[&str]) {
    // The policy is global: the step tests take turns.
    static TURN: Mutex<()> = Mutex::new(());
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let report = std::env::var("PARITY_REPORT").is_ok();
    let mut failures = Vec::new();
    for case in cases {
        let fx = Fixture::load(case);
        let margin: f64 = fx.meta["tie_margin"]
            .split('x')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        let only = std::env::var("PARITY_POLICY").ok();
        for policy in POLICIES {
            if only.as_ref().is_some_and(|p| *p != format!("{policy:?}")) {
                continue;
            }
            if policy == WinogradPolicy::F4 && margin < F4_MARGIN {
                eprintln!("{case} F4: not held (decision margin {margin}× < {F4_MARGIN}×)");
                continue;
            }
            let ratios = crate::error_model::ratios(policy);
            set_winograd_policy(policy);
            let ms = run_case(&fx);
            let on = fx.req("outn");
            let out_err = FACTOR * stage_ratio("out", &ratios) * on[2].max(FLOOR) * on[0];
            let grad_ratio: HashMap<&str, f64> = ms
                .iter()
                .filter_map(|m| Some((m.what.strip_prefix("g.")?, m.rms / m.torch_rms.max(FLOOR))))
                .collect();
            let mut worst: Option<(f64, &Measure)> = None;
            for m in &ms {
                let gr = m
                    .what
                    .strip_prefix("d.")
                    .map_or(1.0, |n| grad_ratio[n].max(1.0));
                let (br, bm) = bounds(m, stage_ratio(&m.what, &ratios), out_err, gr);
                let ratio = (m.rms / br).max(m.max.map_or(0.0, |x| x / bm));
                if worst.is_none_or(|(w, _)| ratio > w) {
                    worst = Some((ratio, m));
                }
                if report {
                    eprintln!(
                        "PARITY {case} {policy:?} {}: rms {:.2e} (torch {:.2e}) max {} (torch {:.2e}){}",
                        m.what,
                        m.rms,
                        m.torch_rms,
                        m.max.map_or("-".into(), |x| format!("{x:.2e}")),
                        m.torch_max,
                        if m.masked > 0 { format!(" [{} left out]", m.masked) } else { String::new() }
                    );
                }
                if m.rms > br || m.max.is_some_and(|x| x > bm) || m.over_lr > 0 {
                    failures.push(format!(
                        "{case} {policy:?} {}: rms {:.2e} (bound {br:.2e}, PyTorch f32 {:.2e}), max {:?} (bound {bm:.2e}, PyTorch f32 {:.2e}), left-out entries over lr: {}",
                        m.what, m.rms, m.torch_rms, m.max, m.torch_max, m.over_lr
                    ));
                }
            }
            let (r, w) = worst.unwrap();
            eprintln!(
                "{case} {policy:?} (error ratio per stage {ratios:.2?}): {} tensors; worst {:.2} of its bound at {} (rms {:.2e}, PyTorch f32 {:.2e}; max {:?}, PyTorch f32 {:.2e})",
                ms.len(),
                r,
                w.what,
                w.rms,
                w.torch_rms,
                w.max,
                w.torch_max
            );
        }
    }
    set_winograd_policy(WinogradPolicy::Auto);
    assert!(
        failures.is_empty(),
        "{} measures over their bounds:\n{}",
        failures.len(),
        failures.join("\n")
    );
}
