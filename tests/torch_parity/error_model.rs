//! How much more rounding error a convolution policy makes than PyTorch float32 on the step's
//! own 3×3 stride-1 layer shapes: the error model behind the per-stage bounds of `step`. Per
//! stage and pass (forward, backward-data, backward-weight) the policy's RMS relative error
//! against f64 is measured here and PyTorch float32's on the same shape and data by the
//! generator (`tests/fixtures/parity/conv_errors.json`); `R = max(1, ours / PyTorch's)` on the
//! stages and passes that run F(4×4,3×3) or F(4×3,3×3), 1 elsewhere.
//!
//! A bug must not widen its own bound: each measured error must also be within the Winograd
//! tests' calibrated per-tensor model for the tile the policy runs (`kernels/tests/winograd.rs`,
//! `per_tensor_bounds`: RMS ≤ `A·ε·√(K + 16)` relative to the exact tensor's RMS, A = 1, 2.5,
//! 5, 5 for F2, F2x3, F4, F4x3, K the products behind an output; for the direct driver the F2
//! value), or `ratios` panics. One input channel dropped of 64 is ~10⁴× over it.

use crate::common::Rng;
use lieposenet::ops::{self, conv2d::ConvCfg};
use lieposenet::{ParamStore, Tape, Tensor};
use lieposenet_kernels::testdata::conv3x3;
use lieposenet_kernels::winograd::{self, Pass, Tile};
use lieposenet_kernels::{set_winograd_policy, winograd_policy, Conv2dGeom, WinogradPolicy};
use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

/// (channels, plane side) of the 3×3 stride-1 convolutions of layer1..layer4 at a 64×64 input,
/// batch 2 (the stride-2 first convolutions of layer2..4 never take Winograd).
const STAGES: [(usize, usize); 4] = [(64, 16), (128, 8), (256, 4), (512, 2)];

/// Exact forward, input gradient and weight gradient of a 3×3, stride-1, pad-1 convolution.
fn exact(x: &Tensor, w: &Tensor, dy: &Tensor) -> [Vec<f64>; 3] {
    let (n, c, h, wd) = (x.shape()[0], x.shape()[1], x.shape()[2], x.shape()[3]);
    let o = w.shape()[0];
    let (xd, wdat, dyd) = (x.data(), w.data(), dy.data());
    let xi = |b: usize, ci: usize, i: usize, j: usize| ((b * c + ci) * h + i) * wd + j;
    let wi = |oi: usize, ci: usize, a: usize, bb: usize| ((oi * c + ci) * 3 + a) * 3 + bb;
    let yi = |b: usize, oi: usize, i: usize, j: usize| ((b * o + oi) * h + i) * wd + j;
    let (mut y, mut dx, mut dw) = (
        vec![0.0; n * o * h * wd],
        vec![0.0; x.len()],
        vec![0.0; w.len()],
    );
    for b in 0..n {
        for oi in 0..o {
            for i in 0..h {
                for j in 0..wd {
                    let g = dyd[yi(b, oi, i, j)] as f64;
                    let mut s = 0.0;
                    for ci in 0..c {
                        for a in 0..3 {
                            for bb in 0..3 {
                                let (ii, jj) = ((i + a) as isize - 1, (j + bb) as isize - 1);
                                if ii < 0 || jj < 0 || ii >= h as isize || jj >= wd as isize {
                                    continue;
                                }
                                let (k, l) =
                                    (xi(b, ci, ii as usize, jj as usize), wi(oi, ci, a, bb));
                                s += wdat[l] as f64 * xd[k] as f64;
                                dx[k] += wdat[l] as f64 * g;
                                dw[l] += xd[k] as f64 * g;
                            }
                        }
                    }
                    y[yi(b, oi, i, j)] = s;
                }
            }
        }
    }
    [y, dx, dw]
}

fn rms_rel(got: &[f32], exact: &[f64]) -> f64 {
    let e: f64 = got
        .iter()
        .zip(exact)
        .map(|(&a, &b)| (a as f64 - b).powi(2))
        .sum();
    let r: f64 = exact.iter().map(|b| b * b).sum();
    (e / r).sqrt()
}

/// RMS relative errors (forward, backward-data, backward-weight) under the current policy.
fn errors(x: &Tensor, w: &Tensor, dy: &Tensor, ex: &[Vec<f64>; 3]) -> [f64; 3] {
    let mut store = ParamStore::new();
    let wid = store.add("w", w.clone(), true);
    let mut tape = Tape::new();
    let xv = tape.leaf(x.clone());
    let xs = tape.share(&xv);
    let y = ops::conv2d(&mut tape, &store, xs, wid, ConvCfg::new(1, 1));
    let yv = tape.value(&y).clone();
    let g = tape.backward(y, dy.clone(), &store);
    let dx = tape.grad(&xv).cloned().expect("input gradient");
    [
        rms_rel(yv.data(), &ex[0]),
        rms_rel(dx.data(), &ex[1]),
        rms_rel(g.get(wid).unwrap().data(), &ex[2]),
    ]
}

/// The tile `policy` runs on `g` in `pass` (None: direct), as `kernels::conv` picks it.
fn tile(policy: WinogradPolicy, g: &Conv2dGeom, pass: Pass) -> Option<Tile> {
    match policy {
        WinogradPolicy::Off => None,
        WinogradPolicy::F2 => Some(Tile::F2),
        WinogradPolicy::F4 => Some(Tile::F4),
        WinogradPolicy::Auto => winograd::choose(g, pass),
    }
}

/// `A` of the calibrated model (see the module comment); the direct driver is held to F2's.
fn model_a(t: Option<Tile>) -> f64 {
    match t {
        None | Some(Tile::F2) => 1.0,
        Some(Tile::F2x3) => 2.5,
        Some(Tile::F4 | Tile::F4x3) => 5.0,
    }
}

/// PyTorch float32's errors per stage and pass, from the generator.
fn torch_errors() -> Vec<[f64; 3]> {
    let path = format!("{}/conv_errors.json", crate::reference::dir());
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let stages: Vec<(usize, usize)> = serde_json::from_value(v["stages"].clone()).unwrap();
    assert_eq!(stages, STAGES, "{path}: stages");
    serde_json::from_value(v["torch_f32_rms_rel"].clone()).unwrap()
}

/// Per stage (layer1..layer4): `max(1, our error under policy / PyTorch float32's)` over the
/// passes that run an F4 tile (1 if none). Measured once per policy on seeded data of the stage's shape (restores
/// the policy it found). Panics where an error is over its calibrated model.
pub fn ratios(policy: WinogradPolicy) -> [f64; 4] {
    static CACHE: OnceLock<Mutex<HashMap<String, [f64; 4]>>> = OnceLock::new();
    let mut cache = CACHE.get_or_init(Default::default).lock().unwrap();
    *cache.entry(format!("{policy:?}")).or_insert_with(|| {
        let torch = torch_errors();
        let was = winograd_policy();
        set_winograd_policy(policy);
        let r = std::array::from_fn(|s| {
            let (c, hw) = STAGES[s];
            let g = conv3x3(2, c, (hw, hw), c, (1, 1));
            let mut rng = Rng::new(7000 + s as u64);
            let x = rng.tensor(&[2, c, hw, hw], 1.0);
            let w = rng.tensor(&[c, c, 3, 3], (3.0 / (9.0 * c as f32)).sqrt());
            let dy = rng.tensor(&[2, c, hw, hw], 1.0);
            let ex = exact(&x, &w, &dy);
            let ours = errors(&x, &w, &dy, &ex);
            let terms = [c * 9, c * 9, 2 * hw * hw];
            let passes = [Pass::Forward, Pass::BackwardData, Pass::BackwardWeight];
            let mut r = 1.0f64;
            for p in 0..3 {
                let t = tile(policy, &g, passes[p]);
                let model = model_a(t) * f32::EPSILON as f64 * (terms[p] as f64 + 16.0).sqrt();
                assert!(
                    ours[p] <= model,
                    "{policy:?} ({t:?}) layer{} {:?}: RMS error {:.2e} over its model {model:.2e}",
                    s + 1,
                    passes[p],
                    ours[p]
                );
                // Direct, F2 and F2x3 are held to the plain bound (they meet it: measured
                // within 4× PyTorch float32 on every tensor); F4's transforms round up to ~20×
                // more per op, so its stages widen the bound by what they measure.
                if matches!(t, Some(Tile::F4 | Tile::F4x3)) {
                    r = r.max(ours[p] / torch[s][p]);
                }
            }
            r
        });
        set_winograd_policy(was);
        r
    })
}
