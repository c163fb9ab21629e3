//! A tape-based reverse-mode autodiff.
//!
//! Each op computes its output value eagerly and, when the tape records, pushes a boxed backward
//! closure that turns the output's gradient into gradients of its inputs (and of parameters).
//! `backward` runs the closures in reverse order.
//!
//! Memory: a [`Var`] is a move-only handle. An op takes its inputs by value, so when the last
//! handle to a value has been consumed and no backward closure needs it, the value is freed at
//! once — in inference mode nothing is saved, so a deep stack keeps only the live values. Values a
//! backward closure reads are "saved" and freed as soon as the last closure that reads them has
//! run. A value used twice (a skip connection) is shared explicitly with [`Tape::share`]; its
//! gradient contributions are summed in place into one buffer.

use crate::params::{Gradients, ParamStore};
use crate::tensor::Tensor;

/// A handle to a value on a [`Tape`]. Not `Clone`: use [`Tape::share`] to use a value twice.
#[derive(Debug, PartialEq, Eq)]
pub struct Var(usize);

impl Var {
    pub fn id(&self) -> usize {
        self.0
    }
}

/// Whether a tape records backward closures.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Recording {
    Grad,
    Inference,
}

type BackwardFn = Box<dyn FnOnce(Tensor, &mut BackCtx<'_>) + Send>;

struct Node {
    value: Option<Tensor>,
    /// Shape, kept after the value is freed (gradients need it).
    shape: Vec<usize>,
    /// Live `Var` handles.
    handles: u32,
    /// Backward closures not yet run that read this value.
    saved_by: u32,
    needs_grad: bool,
    backward: Option<BackwardFn>,
    saved: Vec<usize>,
}

/// The tape: one per training step, dropped at its end.
pub struct Tape {
    nodes: Vec<Node>,
    grads: Vec<Option<Tensor>>,
    recording: Recording,
    live_bytes: usize,
    peak_bytes: usize,
}

impl Default for Tape {
    fn default() -> Self {
        Tape::new()
    }
}

/// What a backward closure sees besides the output's gradient (passed to it by value, so an op
/// may reuse its buffer): saved values, parameters, and the gradient accumulators of inputs and
/// parameters.
pub struct BackCtx<'a> {
    out: usize,
    nodes: &'a [Node],
    grads: &'a mut Vec<Option<Tensor>>,
    pub params: &'a ParamStore,
    pub param_grads: &'a mut Gradients,
}

impl<'a> BackCtx<'a> {
    /// A value this op saved at record time.
    pub fn saved(&self, id: usize) -> &Tensor {
        self.nodes[id]
            .value
            .as_ref()
            .expect("autodiff: a saved value was freed before its backward ran")
    }
    /// The op's own output value (it must have listed [`Tape::OUTPUT`] as saved).
    pub fn output(&self) -> &Tensor {
        self.saved(self.out)
    }
    /// Whether input `id` wants a gradient (inputs such as images do not).
    pub fn needs_grad(&self, id: usize) -> bool {
        self.nodes[id].needs_grad
    }
    /// Adds `g` into input `id`'s gradient, in place if it already has one.
    pub fn accumulate(&mut self, id: usize, g: Tensor) {
        if !self.nodes[id].needs_grad {
            return;
        }
        debug_assert_eq!(g.shape(), &self.nodes[id].shape[..]);
        match &mut self.grads[id] {
            Some(acc) => {
                let _t = crate::profile::scope("gradient sums");
                crate::params::add_into(acc.data_mut(), g.data())
            }
            slot @ None => *slot = Some(g),
        }
    }
}

impl Tape {
    /// A tape that records for `backward`.
    pub fn new() -> Tape {
        Tape::with_recording(Recording::Grad)
    }
    /// A tape that records nothing and frees every value as soon as it is consumed.
    pub fn inference() -> Tape {
        Tape::with_recording(Recording::Inference)
    }
    pub fn with_recording(recording: Recording) -> Tape {
        Tape {
            nodes: Vec::new(),
            grads: Vec::new(),
            recording,
            live_bytes: 0,
            peak_bytes: 0,
        }
    }
    pub fn is_recording(&self) -> bool {
        self.recording == Recording::Grad
    }

    /// Bytes of values currently held by the tape.
    pub fn live_bytes(&self) -> usize {
        self.live_bytes
    }
    /// The most bytes of values the tape has held at once.
    pub fn peak_bytes(&self) -> usize {
        self.peak_bytes
    }
    /// Number of values still held.
    pub fn live_values(&self) -> usize {
        self.nodes.iter().filter(|n| n.value.is_some()).count()
    }

    fn push(&mut self, value: Tensor, needs_grad: bool) -> Var {
        self.live_bytes += value.len() * 4;
        self.peak_bytes = self.peak_bytes.max(self.live_bytes);
        self.nodes.push(Node {
            shape: value.shape().to_vec(),
            value: Some(value),
            handles: 1,
            saved_by: 0,
            needs_grad,
            backward: None,
            saved: Vec::new(),
        });
        self.grads.push(None);
        Var(self.nodes.len() - 1)
    }

    /// A leaf that needs no gradient (an input batch).
    pub fn input(&mut self, value: Tensor) -> Var {
        self.push(value, false)
    }
    /// A leaf whose gradient `backward` computes (read it with [`Tape::grad`]).
    pub fn leaf(&mut self, value: Tensor) -> Var {
        let rec = self.is_recording();
        self.push(value, rec)
    }

    /// A second handle to the same value.
    pub fn share(&mut self, v: &Var) -> Var {
        self.nodes[v.0].handles += 1;
        Var(v.0)
    }

    /// The value behind a handle.
    pub fn value(&self, v: &Var) -> &Tensor {
        self.nodes[v.0]
            .value
            .as_ref()
            .expect("autodiff: value already freed")
    }
    pub fn shape(&self, v: &Var) -> &[usize] {
        &self.nodes[v.0].shape
    }
    pub fn needs_grad(&self, v: &Var) -> bool {
        self.nodes[v.0].needs_grad
    }

    /// The input's value, moved out if this handle is its last use and nothing saved it (so an
    /// elementwise op can work in place), else copied.
    pub fn take_or_clone(&mut self, v: &Var) -> Tensor {
        let n = &mut self.nodes[v.0];
        if n.handles == 1 && n.saved_by == 0 {
            let t = n.value.take().expect("autodiff: value already freed");
            self.live_bytes -= t.len() * 4;
            t
        } else {
            n.value.clone().expect("autodiff: value already freed")
        }
    }

    /// The input's value, moved out if this handle is its last use and nothing saved it;
    /// `None` (the value stays) otherwise. For ops that can reuse an input's buffer.
    pub fn try_take(&mut self, v: &Var) -> Option<Tensor> {
        let n = &mut self.nodes[v.0];
        if n.handles == 1 && n.saved_by == 0 {
            let t = n.value.take().expect("autodiff: value already freed");
            self.live_bytes -= t.len() * 4;
            Some(t)
        } else {
            None
        }
    }

    /// Gives up a handle, freeing the value if nothing needs it any more.
    pub fn release(&mut self, v: Var) {
        let n = &mut self.nodes[v.0];
        n.handles -= 1;
        if n.handles == 0 && n.saved_by == 0 {
            if let Some(t) = n.value.take() {
                self.live_bytes -= t.len() * 4;
            }
        }
    }

    /// Records an op's output. `inputs` are consumed; `saved` lists tape ids (inputs or the
    /// output itself, as [`Tape::OUTPUT`]) whose values the backward closure reads;
    /// `param_grad` says whether the op has trainable parameters.
    pub fn record<F>(
        &mut self,
        value: Tensor,
        inputs: Vec<Var>,
        saved: &[usize],
        param_grad: bool,
        backward: F,
    ) -> Var
    where
        F: FnOnce(Tensor, &mut BackCtx<'_>) + Send + 'static,
    {
        let needs = self.is_recording()
            && (param_grad || inputs.iter().any(|v| self.nodes[v.0].needs_grad));
        let out = self.push(value, needs);
        if needs {
            let saved: Vec<usize> = saved
                .iter()
                .map(|&s| if s == Self::OUTPUT { out.0 } else { s })
                .collect();
            for &s in &saved {
                self.nodes[s].saved_by += 1;
            }
            let node = &mut self.nodes[out.0];
            node.saved = saved;
            node.backward = Some(Box::new(backward));
        }
        for v in inputs {
            self.release(v);
        }
        out
    }

    /// Placeholder id for "the output of the op being recorded" in `record`'s `saved` list.
    pub const OUTPUT: usize = usize::MAX;

    /// Runs the backward sweep from `root` with upstream gradient `seed` (same shape as the
    /// root), returning the parameter gradients. Each saved value is freed as soon as the last
    /// closure that reads it has run, and each intermediate gradient once its op has used it;
    /// gradients of leaves made with [`Tape::leaf`] stay readable with [`Tape::grad`].
    pub fn backward(&mut self, root: Var, seed: Tensor, params: &ParamStore) -> Gradients {
        self.backward_into(root, seed, params, Gradients::new(params.len()))
    }

    /// [`Tape::backward`] accumulating into `pgrads`, which may carry a ready hook
    /// ([`Gradients::on_ready`]) that sees each parameter's gradient as soon as it is final.
    pub fn backward_into(
        &mut self,
        root: Var,
        seed: Tensor,
        params: &ParamStore,
        mut pgrads: Gradients,
    ) -> Gradients {
        assert!(self.is_recording(), "backward on an inference tape");
        assert_eq!(
            seed.shape(),
            &self.nodes[root.0].shape[..],
            "backward: seed shape must match the root"
        );
        let root_id = root.0;
        self.release(root);
        self.grads[root_id] = Some(seed);
        for i in (0..=root_id).rev() {
            let Some(f) = self.nodes[i].backward.take() else {
                continue;
            };
            if let Some(dy) = self.grads[i].take() {
                let mut ctx = BackCtx {
                    out: i,
                    nodes: &self.nodes[..=i],
                    grads: &mut self.grads,
                    params,
                    param_grads: &mut pgrads,
                };
                f(dy, &mut ctx);
            }
            // Whether or not a gradient reached it, the op no longer needs what it saved.
            let saved = std::mem::take(&mut self.nodes[i].saved);
            for s in saved {
                let n = &mut self.nodes[s];
                n.saved_by -= 1;
                if n.saved_by == 0 && n.handles == 0 {
                    if let Some(t) = n.value.take() {
                        self.live_bytes -= t.len() * 4;
                    }
                }
            }
        }
        pgrads
    }

    /// The gradient that `backward` left on a leaf created with [`Tape::leaf`].
    pub fn grad(&self, v: &Var) -> Option<&Tensor> {
        self.grads[v.0].as_ref()
    }
}
