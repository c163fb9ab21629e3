//! Inference's cache of prepared convolution weights (packed or Winograd-transformed, with a
//! batch-norm scale folded in), shared by the ops that read it (the folded inference
//! convolutions) and those that invalidate it (training's `conv2d`). Its own module so that
//! neither kind of op imports the other.

use crate::params::{ParamId, ParamStore};
use lieposenet_kernels as k;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// Inference's prepared convolution weights (packed or Winograd-transformed, batch-norm
/// folded in) for one state of one parameter store, by weight id. Inference at 64×85 spent
/// about a sixth of each batch re-packing the same weights; with this, only the first batch
/// after a change of the parameters does. It holds one network's prepared weights (about the
/// size of the weights, up to 2.3× for Winograd layers) until the parameters change or
/// training resumes ([`release_prepared`]).
struct PreparedCache {
    version: u64,
    layers: HashMap<usize, Arc<k::PreparedConv>>,
}

static PREPARED: Mutex<Option<PreparedCache>> = Mutex::new(None);

/// Whether inference keeps prepared weights (`LIEPOSENET_WEIGHT_CACHE=off` turns it off, to
/// measure or to save the memory). Read once.
fn cache_enabled() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| {
        !matches!(
            std::env::var("LIEPOSENET_WEIGHT_CACHE").as_deref(),
            Ok("off") | Ok("0")
        )
    })
}

/// The prepared weights of conv weight `w` for the store's current state, made by `make` when
/// missing or made for another geometry; `None` when the cache is off.
pub(crate) fn prepared(
    params: &ParamStore,
    w: ParamId,
    g: &k::Conv2dGeom,
    make: impl FnOnce() -> k::PreparedConv,
) -> Option<Arc<k::PreparedConv>> {
    if !cache_enabled() {
        return None;
    }
    let v = params.version();
    {
        let mut c = PREPARED.lock().unwrap_or_else(|e| e.into_inner());
        let c = c.get_or_insert_with(|| PreparedCache {
            version: v,
            layers: HashMap::new(),
        });
        if c.version != v {
            c.layers.clear();
            c.version = v;
        }
        if let Some(p) = c.layers.get(&w.0).filter(|p| p.fits(g)) {
            return Some(p.clone());
        }
    }
    let p = Arc::new(make());
    let mut c = PREPARED.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(c) = c.as_mut().filter(|c| c.version == v) {
        c.layers.insert(w.0, p.clone());
    }
    Some(p)
}

/// Frees inference's prepared weights (training calls it: its weights change every step).
pub fn release_prepared() {
    let mut c = PREPARED.lock().unwrap_or_else(|e| e.into_inner());
    if c.as_ref().is_some_and(|c| !c.layers.is_empty()) {
        *c = None;
    }
}

/// Bytes of prepared weights held (tests and memory reports).
pub fn prepared_bytes() -> usize {
    let c = PREPARED.lock().unwrap_or_else(|e| e.into_inner());
    c.as_ref()
        .map_or(0, |c| c.layers.values().map(|p| p.bytes()).sum())
}

/// Frees the prepared weights when dropped: whoever fills the cache for a while (a trainer's
/// evaluations, an `eval` run) holds one, so the memory does not outlive it in a process that
/// goes on to other work.
#[must_use = "the prepared weights are freed as soon as the scope is dropped"]
pub struct WeightCacheScope {
    _private: (),
}

impl WeightCacheScope {
    pub fn new() -> WeightCacheScope {
        WeightCacheScope { _private: () }
    }
}

impl Default for WeightCacheScope {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for WeightCacheScope {
    fn drop(&mut self) {
        release_prepared();
    }
}
