//! Shared test helpers: deterministic random tensors and a finite-difference gradient checker.
#![allow(dead_code)]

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
/// with central differences of step `h`.
///
/// Tolerance: the ops run in f32, so each evaluation of L carries a rounding error of about
/// √N·|y|·6e-8; divided by 2h = 2e-2 that is ≲ 1e-4 for these small tensors, and the O(h²)
/// truncation error of a central difference on smooth ops is of the same order. `tol` (a few
/// 1e-3, relative to max(1, |g|)) therefore passes only when the analytic gradient is right to
/// about three significant digits, which any wrong term (a missing factor, a dropped sum) fails
/// by orders of magnitude.
pub fn check_gradients(build: Build, params: &ParamStore, x: &Tensor, h: f32, tol: f64) {
    let mut rng = Rng::new(77);
    // Shape of y from one forward.
    let r = {
        let mut p = params.clone();
        let mut tape = Tape::inference();
        let xv = tape.input(x.clone());
        let y = build(&mut tape, &mut p, xv);
        rng.tensor(tape.value(&y).shape(), 1.0)
    };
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

    let mut worst = 0.0f64;
    let mut check = |what: &str, i: usize, analytic: f64, numeric: f64| {
        let err = (analytic - numeric).abs() / numeric.abs().max(1.0);
        worst = worst.max(err);
        assert!(
            err <= tol,
            "{what}[{i}]: analytic {analytic:.6e} vs finite difference {numeric:.6e} (rel err {err:.2e} > {tol:.1e})"
        );
    };
    for i in 0..x.len() {
        let mut xp = x.clone();
        xp.data_mut()[i] += h;
        let mut xm = x.clone();
        xm.data_mut()[i] -= h;
        let fd = (objective(build, params, &xp, &r) - objective(build, params, &xm, &r))
            / (2.0 * h as f64);
        check("d/dx", i, gx.data()[i] as f64, fd);
    }
    for (id, prm) in params.iter() {
        if !prm.trainable {
            continue;
        }
        let g = grads
            .get(id)
            .unwrap_or_else(|| panic!("no gradient for parameter {}", prm.name))
            .clone();
        for i in 0..prm.value.len() {
            let mut pp = params.clone();
            pp.get_mut(id).data_mut()[i] += h;
            let mut pm = params.clone();
            pm.get_mut(id).data_mut()[i] -= h;
            let fd =
                (objective(build, &pp, x, &r) - objective(build, &pm, x, &r)) / (2.0 * h as f64);
            check(&prm.name, i, g.data()[i] as f64, fd);
        }
    }
    let _ = worst;
}

/// Adds a parameter to a store and returns its id.
pub fn param(store: &mut ParamStore, name: &str, t: Tensor) -> ParamId {
    store.add(name, t, true)
}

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
