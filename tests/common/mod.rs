//! Helpers shared by the test binaries; each binary compiles all of them and uses some.
//! Here: deterministic random tensors, a finite-difference gradient checker and the PyTorch
//! fixtures; the modules below for the rest.
#![allow(dead_code)]

pub mod alloc;
pub mod data;
pub mod io;
pub mod lie;
pub mod scratch;

use lieposenet::model::{Arch, PoseNet, PoseNetConfig};
use lieposenet::ops::BatchNormParams;
use lieposenet::{ParamId, ParamStore, Tape, Tensor, Var};

/// Deterministic pseudo-random numbers in [-1, 1) (SplitMix64), so tests need no RNG crate setup.
pub struct Rng(u64);
impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        z ^ (z >> 31)
    }
    pub fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
    pub fn tensor(&mut self, shape: &[usize], scale: f32) -> Tensor {
        let n = shape.iter().product();
        Tensor::from_vec(shape, (0..n).map(|_| self.uniform() * scale).collect())
    }
    /// Values bounded away from zero (|v| ≥ 0.1), for ops with a kink at 0.
    pub fn tensor_away_from_zero(&mut self, shape: &[usize]) -> Tensor {
        let n = shape.iter().product();
        Tensor::from_vec(
            shape,
            (0..n)
                .map(|_| {
                    let u = self.uniform();
                    u.signum() * (0.1 + 0.9 * u.abs())
                })
                .collect(),
        )
    }
}

/// Builds a graph from an input value and a parameter store; returns the output var.
pub type Build<'a> = &'a dyn Fn(&mut Tape, &mut ParamStore, Var) -> Var;

/// L = Σ y·r for a fixed random r, accumulated in f64.
fn objective(build: Build, params: &ParamStore, x: &Tensor, r: &Tensor) -> f64 {
    let mut p = params.clone();
    let mut tape = Tape::inference();
    let xv = tape.input(x.clone());
    let y = build(&mut tape, &mut p, xv);
    let yv = tape.value(&y);
    assert_eq!(yv.shape(), r.shape());
    yv.data()
        .iter()
        .zip(r.data())
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum()
}

/// Compares the tape's gradients of L = Σ y·r (w.r.t. the input and every trainable parameter)
/// with five-point central differences of step `h`.
///
/// Measure: each entry's error is relative, |a − n| / max(|n|, floor), with one floor per
/// gradient tensor (the input's, each parameter's) set by that tensor's own scale and by the
/// finite difference's noise: floor = max(1e-2·max|n|, noise). The noise bound: each f32
/// evaluation of L is off by about Σ|yᵢ·rᵢ|·6e-8 per rounding, a few dozen roundings deep,
/// so ~1e-6·Σ|yᵢrᵢ|, and the five-point difference multiplies it by 1.5/h. So an entry at its tensor's scale is
/// held to `tol` relative, and only entries 100× smaller than the largest (or below the noise)
/// are judged against the floor — no entry is ever compared absolutely against 1.
///
/// Tolerance: the five-point difference's O(h⁴) truncation error on smooth ops is far below
/// 1e-4 relative at h = 1e-2; `tol` (a few 1e-3) therefore passes only when the analytic gradient
/// is right to about three significant digits, which any wrong term (a missing factor, a
/// dropped sum) fails by orders of magnitude.
pub fn check_gradients(build: Build, params: &ParamStore, x: &Tensor, h: f32, tol: f64) {
    let mut rng = Rng::new(77);
    // Shape of y from one forward.
    let (r, yr_abs) = {
        let mut p = params.clone();
        let mut tape = Tape::inference();
        let xv = tape.input(x.clone());
        let y = build(&mut tape, &mut p, xv);
        let r = rng.tensor(tape.value(&y).shape(), 1.0);
        let s: f64 = tape
            .value(&y)
            .data()
            .iter()
            .zip(r.data())
            .map(|(&a, &b)| (a as f64 * b as f64).abs())
            .sum();
        (r, s)
    };
    // The five-point stencil's weights sum to 18/12h in absolute value.
    let noise = 1e-6 * yr_abs * 1.5 / h as f64;
    // Analytic.
    let mut p = params.clone();
    let mut tape = Tape::new();
    let xv = tape.leaf(x.clone());
    let xh = tape.share(&xv);
    let y = build(&mut tape, &mut p, xh);
    let grads = tape.backward(y, r.clone(), &p);
    let gx = tape
        .grad(&xv)
        .cloned()
        .unwrap_or_else(|| Tensor::zeros(x.shape()));

    let check = |what: &str, analytic: &[f32], numeric: &[f64]| {
        let scale = numeric.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let floor = (1e-2 * scale).max(noise).max(1e-30);
        for (i, (&a, &n)) in analytic.iter().zip(numeric).enumerate() {
            let err = (a as f64 - n).abs() / n.abs().max(floor);
            assert!(
                err <= tol,
                "{what}[{i}]: analytic {a:.6e} vs finite difference {n:.6e} (rel err {err:.2e} > \
                 {tol:.1e}; floor {floor:.1e}, largest {scale:.1e})"
            );
        }
    };
    let fd_x: Vec<f64> = (0..x.len())
        .map(|i| {
            let at = |d: f32| {
                let mut xd = x.clone();
                xd.data_mut()[i] += d;
                objective(build, params, &xd, &r)
            };
            five_point(at, h)
        })
        .collect();
    check("d/dx", gx.data(), &fd_x);
    for (id, prm) in params.iter() {
        if !prm.trainable {
            continue;
        }
        let g = grads
            .get(id)
            .unwrap_or_else(|| panic!("no gradient for parameter {}", prm.name))
            .clone();
        let fd: Vec<f64> = (0..prm.value.len())
            .map(|i| {
                let at = |d: f32| {
                    let mut pd = params.clone();
                    pd.get_mut(id).data_mut()[i] += d;
                    objective(build, &pd, x, &r)
                };
                five_point(at, h)
            })
            .collect();
        check(&prm.name, g.data(), &fd);
    }
}

/// The five-point central difference (f(−2h) − 8f(−h) + 8f(h) − f(2h)) / 12h: O(h⁴)
/// truncation error, where the plain central difference's O(h²) term (h²/6 · f⁽³⁾) would
/// dominate a relative check on curved graphs such as BN(train) followed by tanh.
fn five_point(f: impl Fn(f32) -> f64, h: f32) -> f64 {
    (f(-2.0 * h) - 8.0 * f(-h) + 8.0 * f(h) - f(2.0 * h)) / (12.0 * h as f64)
}

/// A PoseNet of `arch` with a `hidden`-wide head (0: none) and `outputs` outputs, the rest of
/// its configuration the default, initialised from `seed`.
pub fn posenet(arch: Arch, hidden: usize, outputs: usize, seed: u64) -> PoseNet {
    let cfg = PoseNetConfig {
        arch,
        hidden,
        outputs,
        ..Default::default()
    };
    PoseNet::new(&cfg, seed).unwrap()
}

/// Adds a parameter to a store and returns its id.
pub fn param(store: &mut ParamStore, name: &str, t: Tensor) -> ParamId {
    store.add(name, t, true)
}

/// A store holding one batch-norm layer of `c` channels: γ = 1 + U(±0.3), β = U(±0.5), running
/// mean U(±0.2), running variance 1.3; momentum 0.1, ε = 1e-5.
pub fn bn_store(rng: &mut Rng, c: usize) -> (ParamStore, BatchNormParams) {
    let mut s = ParamStore::new();
    let mut g = rng.tensor(&[c], 0.3);
    g.data_mut().iter_mut().for_each(|v| *v += 1.0);
    let p = BatchNormParams {
        weight: s.add("bn.weight", g, true),
        bias: s.add("bn.bias", rng.tensor(&[c], 0.5), true),
        running_mean: s.add("bn.running_mean", rng.tensor(&[c], 0.2), false),
        running_var: s.add("bn.running_var", Tensor::full(&[c], 1.3), false),
        momentum: 0.1,
        eps: 1e-5,
    };
    (s, p)
}

/// The conv2d fixture cases (tests/fixtures/README.md): kernel, stride and padding in the name.
pub const CONV_CASES: [&str; 6] = [
    "conv2d_k7s2p3",
    "conv2d_k3s1p1",
    "conv2d_k3s2p1",
    "conv2d_k1s2p0",
    "conv2d_k3s1p0_rect",
    "conv2d_k2s3p1_odd",
];

/// Loads `tests/fixtures/torch/<case>.safetensors`: tensors by key, and the metadata.
pub fn fixture(
    case: &str,
) -> (
    std::collections::HashMap<String, Tensor>,
    std::collections::HashMap<String, String>,
) {
    // LIEPOSENET_FIXTURES points at another fixture folder (e.g. one regenerated with a new seed).
    let dir = std::env::var("LIEPOSENET_FIXTURES")
        .unwrap_or_else(|_| format!("{}/tests/fixtures/torch", env!("CARGO_MANIFEST_DIR")));
    let path = format!("{dir}/{case}.safetensors");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let mut out = std::collections::HashMap::new();
    for (name, view) in st.tensors() {
        assert_eq!(view.dtype(), safetensors::Dtype::F32, "{case}/{name}");
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        out.insert(name.clone(), Tensor::from_vec(view.shape(), data));
    }
    (out, meta.metadata().clone().unwrap_or_default())
}

/// ‖a − b‖∞ / max(‖b‖∞, floor): a norm-wise relative error, so entries that are tiny compared
/// with the rest of the tensor are not held to a relative standard they cannot meet in f32.
pub fn rel_err(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.shape(), b.shape(), "shape mismatch");
    let scale = b
        .data()
        .iter()
        .fold(0.0f32, |m, v| m.max(v.abs()))
        .max(1e-12) as f64;
    a.max_abs_diff(b) as f64 / scale
}

pub fn assert_close(what: &str, a: &Tensor, b: &Tensor, tol: f64) {
    let e = rel_err(a, b);
    assert!(
        e <= tol,
        "{what}: relative error {e:.2e} > {tol:.0e}\n ours  {a:?}\n torch {b:?}"
    );
}

/// The ResNet34 step fixture's weight formula (tests/fixtures/README.md, `resnet34_step_s<seed>`;
/// make_fixtures.py): element i of the j-th state-dict entry. Every BN running statistic and
/// bias is non-trivial, so a swapped or dropped tensor changes a network's outputs.
#[allow(dead_code)]
pub fn formula(name: &str, shape: &[usize], j: usize) -> Tensor {
    let numel: usize = shape.iter().product();
    let data = (0..numel)
        .map(|i| {
            let q = ((i as u64 * i as u64) % 9973) as f64;
            let s = ((0.37 * i as f64 + 1.1 * j as f64) + 0.01 * q).sin();
            let v = if shape.len() >= 2 {
                (2.0 / (numel / shape[0]) as f64).sqrt() * s
            } else if name == "fc.bias" || name == "pose_head.bias" {
                0.01 * s
            } else if name.ends_with(".weight") {
                1.0 + 0.1 * s
            } else if name.ends_with(".bias") {
                0.1 * s
            } else if name.ends_with("running_mean") {
                0.05 * s
            } else if name.ends_with("running_var") {
                1.0 + 0.2 * s * s
            } else {
                panic!("no formula for {name}")
            };
            v as f32
        })
        .collect();
    Tensor::from_vec(shape, data)
}

/// The numbers of a JSON array (panics on anything else).
pub fn json_f64s(v: &serde_json::Value) -> Vec<f64> {
    let a = v.as_array().unwrap_or_else(|| panic!("not an array: {v}"));
    a.iter()
        .map(|x| x.as_f64().unwrap_or_else(|| panic!("not a number: {x}")))
        .collect()
}

/// The whole numbers of a JSON array (panics on anything else).
pub fn json_u64s(v: &serde_json::Value) -> Vec<u64> {
    let a = v.as_array().unwrap_or_else(|| panic!("not an array: {v}"));
    a.iter()
        .map(|x| {
            x.as_u64()
                .unwrap_or_else(|| panic!("not a whole number: {x}"))
        })
        .collect()
}
