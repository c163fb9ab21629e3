//! Batch inference over a loader, and the network's part of an optimisation step.

use super::error::{Result, RunError};
use crate::data::Loader;
use crate::model::PoseNet;
use crate::optim::Adam;
use crate::tensor::Tensor;

/// Raw network outputs for every sample of `loader`, in sample order (evaluation mode).
pub(crate) fn predict_outputs(net: &mut PoseNet, loader: &Loader) -> Result<Vec<Vec<f32>>> {
    let mut out = Vec::with_capacity(loader.len());
    let k = net.cfg.outputs;
    for batch in loader.epoch(0) {
        let b = batch?;
        let imgs = Tensor::from_vec(&[b.n, 3, b.h, b.w], b.images);
        let y = net.predict(imgs);
        out.extend(y.data().chunks(k).map(|c| c.to_vec()));
    }
    Ok(out)
}

/// Per-sample rows: network outputs, and the last layer's input features.
pub(crate) type OutputsAndFeatures = (Vec<Vec<f32>>, Vec<Vec<f32>>);

/// [`predict_outputs`] with each sample's last-layer input features beside its outputs.
pub(crate) fn predict_outputs_features(
    net: &mut PoseNet,
    loader: &Loader,
) -> Result<OutputsAndFeatures> {
    let (mut out, mut feats) = (Vec::new(), Vec::new());
    let k = net.cfg.outputs;
    for batch in loader.epoch(0) {
        let b = batch?;
        let imgs = Tensor::from_vec(&[b.n, 3, b.h, b.w], b.images);
        let (y, f) = net.predict_with_features(imgs);
        out.extend(y.data().chunks(k).map(|c| c.to_vec()));
        let fdim = f.len() / b.n.max(1);
        feats.extend(f.data().chunks(fdim).map(|c| c.to_vec()));
    }
    Ok((out, feats))
}

/// The network's part of an optimisation step (after [`Adam::begin_step`]): one Adam update of
/// every trainable parameter with its gradient, in the store's order. `Trainer::step` runs
/// it; the PyTorch parity test runs it on PyTorch's step to check the deltas it makes.
pub fn update_network(
    adam: &mut Adam,
    params: &mut crate::params::ParamStore,
    grads: &crate::params::Gradients,
    lr: f64,
    wd: f64,
) -> Result<()> {
    let ids: Vec<_> = params
        .iter()
        .filter(|(_, p)| p.trainable)
        .map(|(id, _)| id)
        .collect();
    for id in ids {
        let g = grads
            .get(id)
            .ok_or_else(|| RunError::NoGradient(params.param(id).name.clone()))?;
        let name = params.param(id).name.clone();
        adam.update(&name, params.get_mut(id).data_mut(), g.data(), lr, wd);
    }
    Ok(())
}
