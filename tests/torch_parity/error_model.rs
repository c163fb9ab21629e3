//! How much more rounding error a convolution policy makes than the direct driver, measured on
//! the step's own 3×3 stride-1 layer shapes: the error model behind the per-stage bounds of
//! `step` (PyTorch float32's deviation is a direct-summation engine's, and our direct driver
//! stays within ~2× of it on every tensor, so a policy whose convolutions round R× more than
//! ours direct is held to R× the bound).

use crate::common::Rng;
use lieposenet::ops::{self, conv2d::ConvCfg};
use lieposenet::{ParamStore, Tape, Tensor};
use lieposenet_kernels::{set_winograd_policy, winograd_policy, WinogradPolicy};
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
    let y = ops::conv2d(&mut tape, &mut store, xs, wid, ConvCfg::new(1, 1));
    let yv = tape.value(&y).clone();
    let g = tape.backward(y, dy.clone(), &store);
    let dx = tape.grad(&xv).cloned().expect("input gradient");
    [
        rms_rel(yv.data(), &ex[0]),
        rms_rel(dx.data(), &ex[1]),
        rms_rel(g.get(wid).unwrap().data(), &ex[2]),
    ]
}

/// Per stage (layer1..layer4): `max(1, error under policy / error of the direct driver)`, the
/// worst of the three passes. Measured once per policy on seeded data of the stage's shape
/// (restores the policy it found).
pub fn ratios(policy: WinogradPolicy) -> [f64; 4] {
    static CACHE: OnceLock<Mutex<HashMap<String, [f64; 4]>>> = OnceLock::new();
    let mut cache = CACHE.get_or_init(Default::default).lock().unwrap();
    *cache.entry(format!("{policy:?}")).or_insert_with(|| {
        let was = winograd_policy();
        let r = std::array::from_fn(|s| {
            let (c, hw) = STAGES[s];
            let mut rng = Rng::new(7000 + s as u64);
            let x = rng.tensor(&[2, c, hw, hw], 1.0);
            let w = rng.tensor(&[c, c, 3, 3], (3.0 / (9.0 * c as f32)).sqrt());
            let dy = rng.tensor(&[2, c, hw, hw], 1.0);
            let ex = exact(&x, &w, &dy);
            set_winograd_policy(WinogradPolicy::Off);
            let direct = errors(&x, &w, &dy, &ex);
            set_winograd_policy(policy);
            let ours = errors(&x, &w, &dy, &ex);
            (0..3).map(|p| ours[p] / direct[p]).fold(1.0, f64::max)
        });
        set_winograd_policy(was);
        r
    })
}
