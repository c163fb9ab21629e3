//! Adam with PyTorch's semantics (bias correction, coupled L2 weight decay added to the
//! gradient), and a StepLR schedule.
//!
//! State is keyed by parameter name, so model and loss parameters can live in separate groups
//! (each update says its own lr and weight decay) and checkpoints store it by name.

use std::collections::BTreeMap;

/// First and second moment of one parameter.
#[derive(Clone, Debug, PartialEq)]
pub struct Moments {
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

#[derive(Clone, Debug)]
pub struct Adam {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken (PyTorch's `state['step']`, the same for every parameter here).
    pub t: u64,
    pub state: BTreeMap<String, Moments>,
}

impl Default for Adam {
    fn default() -> Self {
        Adam::new(0.9, 0.999, 1e-8)
    }
}

impl Adam {
    pub fn new(beta1: f64, beta2: f64, eps: f64) -> Adam {
        Adam {
            beta1,
            beta2,
            eps,
            t: 0,
            state: BTreeMap::new(),
        }
    }

    /// Starts a step: call once before the `update`s of that step.
    pub fn begin_step(&mut self) {
        self.t += 1;
    }

    /// One Adam update of `value` with gradient `grad`:
    /// g ← grad + wd·p; m ← β₁m + (1−β₁)g; v ← β₂v + (1−β₂)g²;
    /// p ← p − lr/(1−β₁ᵗ) · m / (√v/√(1−β₂ᵗ) + ε).
    pub fn update(&mut self, name: &str, value: &mut [f32], grad: &[f32], lr: f64, wd: f64) {
        assert!(self.t > 0, "Adam::update before begin_step");
        assert_eq!(
            value.len(),
            grad.len(),
            "Adam: gradient of {name} has the wrong length"
        );
        let st = self
            .state
            .entry(name.to_string())
            .or_insert_with(|| Moments {
                m: vec![0.0; value.len()],
                v: vec![0.0; value.len()],
            });
        assert_eq!(
            st.m.len(),
            value.len(),
            "Adam: state of {name} has the wrong length"
        );
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        // 1 − β in f64, then rounded, as PyTorch passes them: 1 − 0.999f32 is 1.3e-5 off
        // 0.001, which made every step 6.4e-6 (relative) larger than PyTorch's
        // (tests/torch_parity's Adam deltas on the small tensors show it).
        let (ob1, ob2) = ((1.0 - self.beta1) as f32, (1.0 - self.beta2) as f32);
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let step = (lr / bc1) as f32;
        let rbc2 = (1.0 / bc2.sqrt()) as f32;
        let (eps, wd) = (self.eps as f32, wd as f32);
        let c = AdamConsts {
            b1,
            b2,
            ob1,
            ob2,
            step,
            rbc2,
            eps,
            wd,
        };
        let upd = |value: &mut [f32], grad: &[f32], m: &mut [f32], v: &mut [f32]| {
            adam_chunk(value, grad, m, v, &c)
        };
        // Elementwise, so splitting over threads changes no result; ResNet34's 21 M weights
        // make this a measurable share of a step.
        const CHUNK: usize = 1 << 15;
        if value.len() >= 2 * CHUNK {
            use rayon::prelude::*;
            value
                .par_chunks_mut(CHUNK)
                .zip(grad.par_chunks(CHUNK))
                .zip(st.m.par_chunks_mut(CHUNK))
                .zip(st.v.par_chunks_mut(CHUNK))
                .for_each(|(((p, g), m), v)| upd(p, g, m, v));
        } else {
            upd(value, grad, &mut st.m, &mut st.v);
        }
    }
}

/// One step's constants of [`Adam::update`].
struct AdamConsts {
    b1: f32,
    b2: f32,
    /// 1 − β₁, 1 − β₂.
    ob1: f32,
    ob2: f32,
    step: f32,
    rbc2: f32,
    eps: f32,
    wd: f32,
}

crate::simd::simd_fn!(
    /// The update over one chunk, from the AVX2 build when the kernels run on it: 8 lanes
    /// instead of the baseline's 4 made one update of 21.8 M weights about a tenth faster, and
    /// `sqrt` and `/` round exactly in every width, so both copies give the same bits.
    fn adam_chunk(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamConsts) -> ()
        => adam_chunk_body
);

#[inline(always)]
fn adam_chunk_body(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: &AdamConsts) {
    let n = p.len().min(g.len()).min(m.len()).min(v.len());
    let (p, g, m, v) = (&mut p[..n], &g[..n], &mut m[..n], &mut v[..n]);
    for i in 0..n {
        let gi = g[i] + c.wd * p[i];
        m[i] = c.b1 * m[i] + c.ob1 * gi;
        v[i] = c.b2 * v[i] + c.ob2 * gi * gi;
        p[i] -= c.step * m[i] / (v[i].sqrt() * c.rbc2 + c.eps);
    }
}

/// StepLR: the learning rate is multiplied by `gamma` every `step_size` epochs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct StepLr {
    pub step_size: usize,
    pub gamma: f64,
}

impl StepLr {
    pub fn lr(&self, base: f64, epoch: usize) -> f64 {
        if self.step_size == 0 {
            return base;
        }
        base * self.gamma.powi((epoch / self.step_size) as i32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_by_lr() {
        // With bias correction the first step is lr·sign(g) (up to ε).
        let mut a = Adam::default();
        let mut p = vec![1.0f32, -2.0];
        a.begin_step();
        a.update("p", &mut p, &[0.5, -3.0], 0.1, 0.0);
        assert!(
            (p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6,
            "{p:?}"
        );
    }

    #[test]
    fn matches_a_hand_computed_second_step_with_weight_decay() {
        let mut a = Adam::default();
        let mut p = vec![1.0f32];
        let (lr, wd) = (0.01, 0.1);
        let mut m = 0.0f64;
        let mut v = 0.0f64;
        let mut q = 1.0f64;
        for (t, g) in [(1, 0.3f64), (2, -0.2)] {
            a.begin_step();
            a.update("p", &mut p, &[g as f32], lr, wd);
            let g = g + wd * q;
            m = 0.9 * m + 0.1 * g;
            v = 0.999 * v + 0.001 * g * g;
            let mh = m / (1.0 - 0.9f64.powi(t));
            let vh = v / (1.0 - 0.999f64.powi(t));
            q -= lr * mh / (vh.sqrt() + 1e-8);
        }
        assert!((p[0] as f64 - q).abs() < 1e-6, "{} vs {q}", p[0]);
    }

    #[test]
    fn step_lr_halves_every_20_epochs() {
        let s = StepLr {
            step_size: 20,
            gamma: 0.5,
        };
        assert_eq!(s.lr(1e-4, 19), 1e-4);
        assert_eq!(s.lr(1e-4, 20), 5e-5);
        assert_eq!(s.lr(1e-4, 45), 2.5e-5);
    }
}
