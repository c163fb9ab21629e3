//! Named parameters and buffers, and the gradients found for them.
//!
//! A network's state is a flat list of named tensors (torchvision's names, e.g.
//! `layer2.0.downsample.1.weight`), so checkpoints and `.pth` files map onto it one to one.

use crate::tensor::Tensor;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};

/// Index of a tensor in a [`ParamStore`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ParamId(pub usize);

/// A named tensor. Buffers (batch-norm running statistics) are not trainable.
#[derive(Clone, Debug)]
pub struct Param {
    pub name: String,
    pub value: Tensor,
    pub trainable: bool,
}

/// All parameters and buffers of a model, in registration order.
#[derive(Clone, Debug, Default)]
pub struct ParamStore {
    params: Vec<Param>,
    index: HashMap<String, usize>,
    /// Changes with every mutable access: a number no other store state ever had (a clone
    /// shares it until either side changes), so caches of values derived from the tensors
    /// (inference's prepared weights) can tell when they are stale.
    version: u64,
}

/// Source of [`ParamStore::version`]s: unique across all stores of the process.
static NEXT_VERSION: AtomicU64 = AtomicU64::new(1);

impl ParamStore {
    pub fn new() -> ParamStore {
        ParamStore::default()
    }

    /// The state's version (see the field): equal versions mean equal contents.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Marks the contents as changed (every `&mut` access calls it).
    fn touch(&mut self) {
        self.version = NEXT_VERSION.fetch_add(1, Ordering::Relaxed);
    }

    /// Registers a tensor; names must be unique (a duplicate is a model-building bug).
    pub fn add(&mut self, name: &str, value: Tensor, trainable: bool) -> ParamId {
        self.touch();
        assert!(
            !self.index.contains_key(name),
            "parameter {name} registered twice"
        );
        let id = self.params.len();
        self.index.insert(name.to_string(), id);
        self.params.push(Param {
            name: name.to_string(),
            value,
            trainable,
        });
        ParamId(id)
    }

    pub fn len(&self) -> usize {
        self.params.len()
    }
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }
    pub fn get(&self, id: ParamId) -> &Tensor {
        &self.params[id.0].value
    }
    pub fn get_mut(&mut self, id: ParamId) -> &mut Tensor {
        self.touch();
        &mut self.params[id.0].value
    }
    pub fn param(&self, id: ParamId) -> &Param {
        &self.params[id.0]
    }
    pub fn id(&self, name: &str) -> Option<ParamId> {
        self.index.get(name).map(|&i| ParamId(i))
    }
    pub fn by_name(&self, name: &str) -> Option<&Tensor> {
        self.id(name).map(|id| self.get(id))
    }
    pub fn iter(&self) -> impl Iterator<Item = (ParamId, &Param)> {
        self.params.iter().enumerate().map(|(i, p)| (ParamId(i), p))
    }
    pub fn iter_mut(&mut self) -> impl Iterator<Item = (ParamId, &mut Param)> {
        self.touch();
        self.params
            .iter_mut()
            .enumerate()
            .map(|(i, p)| (ParamId(i), p))
    }
    /// Number of trainable scalars.
    pub fn num_trainable(&self) -> usize {
        self.params
            .iter()
            .filter(|p| p.trainable)
            .map(|p| p.value.len())
            .sum()
    }

    /// Copies values from a named list (a checkpoint or `.pth` state dict). Every tensor of the
    /// store must be present with the same shape unless `allow_missing` names it; extra entries
    /// are reported back so callers can decide whether they matter.
    pub fn load_named(
        &mut self,
        tensors: &[(String, Tensor)],
        allow_missing: &dyn Fn(&str) -> bool,
    ) -> Result<Vec<String>, String> {
        self.touch();
        let mut seen = vec![false; self.params.len()];
        let mut unused = Vec::new();
        for (name, t) in tensors {
            match self.index.get(name.as_str()) {
                Some(&i) => {
                    let p = &mut self.params[i];
                    if p.value.shape() != t.shape() {
                        return Err(format!(
                            "tensor {name}: the model expects shape {:?}, the file has {:?}",
                            p.value.shape(),
                            t.shape()
                        ));
                    }
                    p.value.data_mut().copy_from_slice(t.data());
                    seen[i] = true;
                }
                None => unused.push(name.clone()),
            }
        }
        let missing: Vec<&str> = self
            .params
            .iter()
            .zip(&seen)
            .filter(|(p, &s)| !s && !allow_missing(&p.name))
            .map(|(p, _)| p.name.as_str())
            .collect();
        if !missing.is_empty() {
            return Err(format!(
                "{} tensors missing from the file, e.g. {}",
                missing.len(),
                missing[..missing.len().min(5)].join(", ")
            ));
        }
        Ok(unused)
    }
}

/// Called with a parameter's gradient once it is final (see [`Gradients::on_ready`]).
pub(crate) type ReadyHook = Box<dyn FnMut(ParamId, &Tensor) + Send>;

/// Gradients of the trainable parameters, indexed like the [`ParamStore`] they belong to.
#[derive(Default)]
pub struct Gradients {
    grads: Vec<Option<Tensor>>,
    /// Contributions accumulated so far, per parameter.
    counts: Vec<u32>,
    /// Contributions expected per parameter, and the hook run when the last one arrives.
    ready: Option<(Vec<u32>, ReadyHook)>,
}

impl std::fmt::Debug for Gradients {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Gradients")
            .field("grads", &self.grads)
            .field("counts", &self.counts)
            .field("ready_hook", &self.ready.is_some())
            .finish()
    }
}

impl Gradients {
    pub fn new(n: usize) -> Gradients {
        Gradients {
            grads: (0..n).map(|_| None).collect(),
            counts: vec![0; n],
            ready: None,
        }
    }

    /// Runs `hook` on a parameter's gradient as soon as its last contribution has been
    /// accumulated, `expected[id]` being how many it gets (a parameter used k times in the graph
    /// gets k; [`Gradients::contributions`] after one backward gives the counts). Lets a caller
    /// start work on finished gradients (e.g. reducing them across processes) while backward
    /// goes on.
    pub fn on_ready(mut self, expected: Vec<u32>, hook: ReadyHook) -> Gradients {
        self.ready = Some((expected, hook));
        self
    }

    /// How many contributions each parameter's gradient has received.
    pub fn contributions(&self) -> &[u32] {
        &self.counts
    }

    /// The gradient of `id`, writable (to replace it by a reduced one).
    pub fn get_mut(&mut self, id: ParamId) -> Option<&mut Tensor> {
        self.grads.get_mut(id.0).and_then(|g| g.as_mut())
    }

    fn grow(&mut self, id: ParamId) {
        if self.grads.len() <= id.0 {
            self.grads.resize_with(id.0 + 1, || None);
        }
        if self.counts.len() <= id.0 {
            self.counts.resize(id.0 + 1, 0);
        }
    }

    /// Counts a contribution to `id` and runs the ready hook if it was the last expected one.
    fn contributed(&mut self, id: ParamId) {
        self.counts[id.0] += 1;
        if let Some((expected, hook)) = &mut self.ready {
            if expected.get(id.0) == Some(&self.counts[id.0]) {
                if let Some(g) = &self.grads[id.0] {
                    hook(id, g);
                }
            }
        }
    }
    pub fn get(&self, id: ParamId) -> Option<&Tensor> {
        self.grads.get(id.0).and_then(|g| g.as_ref())
    }
    /// The gradient of the parameter called `name`, if it received one.
    pub fn by_name(&self, params: &ParamStore, name: &str) -> Option<&Tensor> {
        params.id(name).and_then(|id| self.get(id))
    }
    pub fn take(&mut self, id: ParamId) -> Option<Tensor> {
        self.grads.get_mut(id.0).and_then(|g| g.take())
    }

    /// Adds `g` into the gradient of `id` in place (the first contribution is moved in).
    pub fn accumulate(&mut self, id: ParamId, g: Tensor) {
        self.grow(id);
        match &mut self.grads[id.0] {
            Some(acc) => add_into(acc.data_mut(), g.data()),
            slot @ None => *slot = Some(g),
        }
        self.contributed(id);
    }

    /// Adds a slice into the gradient of `id`, creating it with `shape` if absent.
    pub fn accumulate_slice(&mut self, id: ParamId, shape: &[usize], g: &[f32]) {
        self.grow(id);
        match &mut self.grads[id.0] {
            Some(acc) => add_into(acc.data_mut(), g),
            slot @ None => *slot = Some(Tensor::from_vec(shape, g.to_vec())),
        }
        self.contributed(id);
    }
}

/// `acc += g`, elementwise.
pub(crate) fn add_into(acc: &mut [f32], g: &[f32]) {
    assert_eq!(acc.len(), g.len(), "gradient length mismatch");
    for (a, b) in acc.iter_mut().zip(g) {
        *a += *b;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    #[test]
    fn ready_hook_runs_once_per_parameter_after_its_last_contribution() {
        let seen = Arc::new(Mutex::new(Vec::new()));
        let s2 = Arc::clone(&seen);
        let mut g = Gradients::new(3).on_ready(
            vec![2, 1, 0],
            Box::new(move |id, t| s2.lock().unwrap().push((id.0, t.data().to_vec()))),
        );
        g.accumulate(ParamId(0), Tensor::from_vec(&[2], vec![1.0, 2.0]));
        assert!(
            seen.lock().unwrap().is_empty(),
            "fired before the last contribution"
        );
        g.accumulate_slice(ParamId(1), &[1], &[5.0]);
        g.accumulate_slice(ParamId(0), &[2], &[0.5, 0.5]);
        assert_eq!(
            *seen.lock().unwrap(),
            vec![(1, vec![5.0]), (0, vec![1.5, 2.5])],
            "each gradient once, final, in the order finished"
        );
        assert_eq!(g.contributions(), &[2, 1, 0]);
    }
}
