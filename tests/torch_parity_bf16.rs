//! bf16 parity with PyTorch's fastest CPU mode: one ResNet34 + PoseNet training step (the
//! formula weights of `tests/fixtures/make_fixtures.py`, seed 1613) under `--precision bf16`
//! against PyTorch's float64 run of it, beside PyTorch's own bf16 run (autocast, channels_last)
//! against the same float64 run, from `tests/fixtures/make_bf16_fixture.py`.
//!
//! Compared: the output (max relative error), the loss, and every parameter gradient through
//! 64 random ±1 projections (the fixture's sketches, since full float64 gradients are 21.8 M
//! numbers): `|S g − S g64| / |S g64|` estimates a gradient's norm-wise relative error, and a
//! permuted, dropped or sign-flipped block of entries moves it. Our error must be at most 2×
//! PyTorch bf16's: on the output, on the loss, and on all gradients together (their errors'
//! squares summed over the tensors, relative to the gradients'); per tensor the ratio is
//! printed. Run on both kinds of layer bf16 mixes: f32 Winograd F4 on every 3×3 stride-1 layer
//! with bf16 direct convolution elsewhere, and bf16 direct everywhere (`LIEPOSENET_WINOGRAD=off`,
//! the closer twin of autocast), every direct layer on the bf16 kernel however few its pixels.

mod common;
use common::{fixture, formula};
use lieposenet::ops::Mode;
use lieposenet::{Tape, Tensor};
use lieposenet_kernels::{
    set_bf16_min_columns, set_precision, set_winograd_policy, Precision, WinogradPolicy,
};

const CASE: &str = "bf16_step_s1613";
const K: usize = 64;
const FACTOR: f64 = 2.0;

fn splitmix64(z: u64) -> u64 {
    let z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    let z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The fixture's sketch of tensor `j`: 64 sums of ±g[i], sign r = bit r of
/// splitmix64((j << 40) ^ i).
fn sketch(j: usize, g: &[f32]) -> [f64; K] {
    let mut s = [0f64; K];
    for (i, &v) in g.iter().enumerate() {
        let h = splitmix64(((j as u64) << 40) ^ i as u64);
        let v = v as f64;
        for (r, acc) in s.iter_mut().enumerate() {
            *acc += if (h >> r) & 1 == 1 { -v } else { v };
        }
    }
    s
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

fn max_rel(a: &[f32], b: &[f32]) -> f64 {
    let num = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .fold(0.0, f64::max);
    num / b.iter().map(|&y| (y as f64).abs()).fold(0.0, f64::max)
}

/// One step in bf16 on the current policy; checks it against the fixture and returns the
/// gradients' overall relative error (ours, PyTorch bf16's).
fn step_case(what: &str) -> (f64, f64) {
    let (t, m) = fixture(CASE);
    let names: Vec<&str> = m["names"].split(',').collect();
    let mut net = common::posenet(lieposenet::model::Arch::ResNet34, 2048, 28, 0);
    let sd = net.state_dict();
    let ours: Vec<&str> = sd.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        ours, names,
        "state-dict names and order must be torchvision's"
    );
    let weights: Vec<(String, Tensor)> = sd
        .iter()
        .enumerate()
        .map(|(j, (n, w))| (n.clone(), formula(n, w.shape(), j)))
        .collect();
    net.load_all(&weights).unwrap();

    let mut tape = Tape::new();
    let xv = tape.input(t["x"].clone());
    let out = net.forward(&mut tape, xv, Mode::Train, 0);
    let o = tape.value(&out).clone();
    let target = t["target"].data();
    let n = o.len() as f64;
    let loss = o
        .data()
        .iter()
        .zip(target)
        .map(|(&a, &b)| ((a - b) as f64).powi(2))
        .sum::<f64>()
        / n;
    let seed: Vec<f32> = o
        .data()
        .iter()
        .zip(target)
        .map(|(&a, &b)| (2.0 * (a as f64 - b as f64) / n) as f32)
        .collect();
    let grads = tape.backward(out, Tensor::from_vec(o.shape(), seed), &net.params);

    let (e_out, t_out) = (
        max_rel(o.data(), t["out64"].data()),
        max_rel(t["outbf"].data(), t["out64"].data()),
    );
    let l64 = t["loss64"].data()[0] as f64;
    let (e_loss, t_loss) = (
        (loss - l64).abs() / l64,
        (t["lossbf"].data()[0] as f64 - l64).abs() / l64,
    );
    eprintln!("{what}: out max rel error ours {e_out:.2e}, PyTorch bf16 {t_out:.2e}; loss {e_loss:.2e} vs {t_loss:.2e}");
    assert!(
        e_out <= FACTOR * t_out,
        "{what}: output error {e_out:.2e} over {FACTOR}× PyTorch bf16's {t_out:.2e}"
    );
    assert!(
        e_loss <= FACTOR * t_loss + 1e-6,
        "{what}: loss error {e_loss:.2e} over {FACTOR}× PyTorch bf16's {t_loss:.2e}"
    );

    // All gradients: Σ |S e|² / Σ |S g64|² (ours), against PyTorch bf16's exact Σ |e|² / Σ |g64|²
    // rebuilt from its per-tensor relative errors and the sketches' norms (|S g| ≈ 8 |g|).
    let (mut num, mut num_t, mut den) = (0f64, 0f64, 0f64);
    let mut worst: (f64, &str) = (0.0, "");
    for (j, (name, _)) in weights.iter().enumerate() {
        let Some(p) = net
            .params
            .iter()
            .find(|(_, p)| &p.name == name)
            .map(|(id, _)| id)
        else {
            continue;
        };
        let Some(g) = grads.get(p) else { continue };
        let s64: Vec<f64> = t[&format!("sk64.{name}")]
            .data()
            .iter()
            .map(|&v| v as f64)
            .collect();
        let s = sketch(j, g.data());
        let e: Vec<f64> = s.iter().zip(&s64).map(|(a, b)| a - b).collect();
        let (ours_rel, n64) = (norm(&e) / norm(&s64).max(1e-300), norm(&s64));
        let torch_rel = t[&format!("errbf.{name}")].data()[1] as f64;
        num += norm(&e).powi(2);
        num_t += (torch_rel * n64).powi(2);
        den += n64 * n64;
        let ratio = ours_rel / torch_rel.max(1e-12);
        if ratio > worst.0 {
            worst = (ratio, name);
        }
    }
    let (ours, torch) = ((num / den).sqrt(), (num_t / den).sqrt());
    eprintln!("{what}: all gradients, relative error ours {ours:.3e}, PyTorch bf16 {torch:.3e}; worst tensor ratio {:.2} at {}", worst.0, worst.1);
    assert!(
        ours <= FACTOR * torch,
        "{what}: gradient error {ours:.3e} over {FACTOR}× PyTorch bf16's {torch:.3e}"
    );
    (ours, torch)
}

#[test]
fn bf16_step_is_as_close_to_float64_as_pytorch_bf16() {
    set_precision(Precision::Bf16);
    // Every direct layer on the bf16 kernel, however few its pixels (batch 2 at 64×64).
    set_bf16_min_columns(0);
    set_winograd_policy(WinogradPolicy::F4);
    step_case("bf16, f32 Winograd F4 on the 3×3/1 layers");
    if lieposenet_kernels::bf16::Bf16Path::Avx512Bf16.supported() {
        // The portable emulation would take minutes on every layer; it is bit-identical to
        // the hardware path (kernels/tests/bf16_conv.rs), so its numerics are covered above.
        set_winograd_policy(WinogradPolicy::Off);
        step_case("bf16 direct everywhere");
    }
    set_precision(Precision::Fp32);
    set_bf16_min_columns(512);
}
