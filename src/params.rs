//! Named parameters and buffers, and the gradients found for them.
//!
//! A network's state is a flat list of named tensors (torchvision's names, e.g.
//! `layer2.0.downsample.1.weight`), so checkpoints and `.pth` files map onto it one to one.

use crate::tensor::Tensor;
use std::collections::HashMap;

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
}

impl ParamStore {
    pub fn new() -> ParamStore {
        ParamStore::default()
    }

    /// Registers a tensor; names must be unique (a duplicate is a model-building bug).
    pub fn add(&mut self, name: &str, value: Tensor, trainable: bool) -> ParamId {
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

/// Gradients of the trainable parameters, indexed like the [`ParamStore`] they belong to.
#[derive(Debug, Default)]
pub struct Gradients {
    grads: Vec<Option<Tensor>>,
}

impl Gradients {
    pub fn new(n: usize) -> Gradients {
        Gradients {
            grads: (0..n).map(|_| None).collect(),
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
        if self.grads.len() <= id.0 {
            self.grads.resize_with(id.0 + 1, || None);
        }
        match &mut self.grads[id.0] {
            Some(acc) => add_into(acc.data_mut(), g.data()),
            slot @ None => *slot = Some(g),
        }
    }

    /// Adds a slice into the gradient of `id`, creating it with `shape` if absent.
    pub fn accumulate_slice(&mut self, id: ParamId, shape: &[usize], g: &[f32]) {
        if self.grads.len() <= id.0 {
            self.grads.resize_with(id.0 + 1, || None);
        }
        match &mut self.grads[id.0] {
            Some(acc) => add_into(acc.data_mut(), g),
            slot @ None => *slot = Some(Tensor::from_vec(shape, g.to_vec())),
        }
    }
}

/// `acc += g`, elementwise.
pub(crate) fn add_into(acc: &mut [f32], g: &[f32]) {
    assert_eq!(acc.len(), g.len(), "gradient length mismatch");
    for (a, b) in acc.iter_mut().zip(g) {
        *a += *b;
    }
}
