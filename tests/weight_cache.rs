//! Inference's prepared (packed, batch-norm-folded) convolution weights: reused while the
//! parameters are unchanged, rebuilt after any change, freed when training resumes. In a
//! binary of its own, its tests one at a time (the cache is process-wide).

mod common;
use common::{assert_close, bn_store, param, posenet, Rng};
use lieposenet::model::Arch;
use lieposenet::ops::{self, conv2d::ConvCfg, weight_cache, BatchNormParams, Mode};
use lieposenet::{ParamStore, Tape, Tensor};

/// conv → BN(eval) → ReLU without the fold (and without the cache): the reference.
fn chain(store: &ParamStore, w: lieposenet::ParamId, p: BatchNormParams, x: &Tensor) -> Tensor {
    let mut ps = store.clone();
    let mut t = Tape::inference();
    let xv = t.input(x.clone());
    let y = ops::conv2d(&mut t, &ps, xv, w, ConvCfg::new(1, 1));
    let y = ops::batch_norm2d(&mut t, &mut ps, y, p, Mode::Eval);
    let y = ops::relu(&mut t, y);
    t.value(&y).clone()
}

fn folded(store: &ParamStore, w: lieposenet::ParamId, p: &BatchNormParams, x: &Tensor) -> Tensor {
    let mut t = Tape::inference();
    let xv = t.input(x.clone());
    let conv_bn = ops::ConvBn {
        w,
        cfg: ConvCfg::new(1, 1),
        bn: *p,
    };
    let y = ops::conv_bn_eval(&mut t, store, xv, conv_bn, None, true);
    t.value(&y).clone()
}

/// The tests take turns: each asserts on the one process-wide cache.
static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn prepared_weights_follow_every_change_of_the_parameters() {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let mut rng = Rng::new(3);
    let (c_in, c_out) = (32, 48);
    let (mut store, p) = bn_store(&mut rng, c_out);
    let w = param(
        &mut store,
        "conv.weight",
        rng.tensor(&[c_out, c_in, 3, 3], 0.2),
    );
    let x = rng.tensor(&[16, c_in, 14, 15], 1.0);

    // First batch prepares, the second reuses: the same bits, and memory is held.
    weight_cache::release_prepared();
    let v0 = store.version();
    let first = folded(&store, w, &p, &x);
    assert!(weight_cache::prepared_bytes() > 0, "nothing was prepared");
    let again = folded(&store, w, &p, &x);
    assert_eq!(first, again);
    assert_eq!(store.version(), v0, "inference must not count as a change");
    assert_close("fold", &first, &chain(&store, w, p, &x), 1e-5);

    // A changed weight, a changed batch-norm statistic, a loaded state: each is seen at once.
    store.get_mut(w).data_mut()[5] += 0.5;
    assert_ne!(store.version(), v0);
    let y = folded(&store, w, &p, &x);
    assert_ne!(y, first);
    assert_close("after get_mut", &y, &chain(&store, w, p, &x), 1e-5);
    for (_, prm) in store.iter_mut() {
        if prm.name == "bn.running_var" {
            prm.value.data_mut()[0] = 4.0;
        }
    }
    let y2 = folded(&store, w, &p, &x);
    assert_ne!(y2, y);
    assert_close("after iter_mut", &y2, &chain(&store, w, p, &x), 1e-5);
    let named: Vec<(String, Tensor)> = store
        .iter()
        .map(|(_, prm)| {
            let mut t = prm.value.clone();
            if prm.name == "conv.weight" {
                t.data_mut().iter_mut().for_each(|v| *v *= -1.0);
            }
            (prm.name.clone(), t)
        })
        .collect();
    store.load_named(&named, &|_| false).unwrap();
    let y3 = folded(&store, w, &p, &x);
    assert_ne!(y3, y2);
    assert_close("after load_named", &y3, &chain(&store, w, p, &x), 1e-5);

    // A clone shares the state (and may share the prepared weights) until either changes.
    let mut other = store.clone();
    assert_eq!(other.version(), store.version());
    assert_eq!(folded(&other, w, &p, &x), y3);
    other.get_mut(w).data_mut()[0] = 9.0;
    assert_ne!(other.version(), store.version());
    assert_close(
        "clone",
        &folded(&other, w, &p, &x),
        &chain(&other, w, p, &x),
        1e-5,
    );
    assert_eq!(folded(&store, w, &p, &x), y3);

    // A training-mode convolution frees the prepared weights.
    assert!(weight_cache::prepared_bytes() > 0);
    let mut t = Tape::new();
    let xv = t.input(x.clone());
    let _ = ops::conv2d(&mut t, &store, xv, w, ConvCfg::new(1, 1));
    assert_eq!(weight_cache::prepared_bytes(), 0);
}

/// The network's own inference path keeps the parameters' version, so every batch after the
/// first reuses the prepared weights, and gives the same outputs as the first.
#[test]
fn predict_reuses_prepared_weights() {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let mut net = posenet(Arch::ResNet18, 64, 7, 1);
    let mut rng = Rng::new(9);
    let img = rng.tensor(&[2, 3, 48, 64], 1.0);
    let v = net.params.version();
    let first = net.predict(img.clone());
    assert_eq!(
        net.params.version(),
        v,
        "predict changed the parameters' version"
    );
    let held = weight_cache::prepared_bytes();
    assert!(held > 0, "predict prepared no weights");
    let second = net.predict(img);
    assert_eq!(first, second);
    assert_eq!(weight_cache::prepared_bytes(), held);
}

/// A `WeightCacheScope` frees what inference prepared inside it when it is dropped.
#[test]
fn weight_cache_scope_frees_on_drop() {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let mut net = posenet(Arch::ResNet18, 0, 7, 2);
    let img = Rng::new(4).tensor(&[1, 3, 32, 32], 1.0);
    weight_cache::release_prepared();
    {
        let _scope = weight_cache::WeightCacheScope::new();
        let first = net.predict(img.clone());
        assert!(
            weight_cache::prepared_bytes() > 0,
            "predict prepared no weights"
        );
        assert_eq!(net.predict(img.clone()), first);
        assert!(
            weight_cache::prepared_bytes() > 0,
            "freed before the scope ended"
        );
    }
    assert_eq!(
        weight_cache::prepared_bytes(),
        0,
        "the scope left weights behind"
    );
}

#[test]
fn a_trainer_frees_the_weights_its_evaluations_prepared_when_it_drops() {
    let _turn = TURN.lock().unwrap_or_else(|e| e.into_inner());
    let scene = common::scratch::tiny_scene(common::scratch::dir("cache", "scene"), 6);
    let cfg = lieposenet::run::TrainConfig {
        data: scene,
        arch: lieposenet::model::Arch::ResNet18,
        hidden: 0,
        epochs: 1,
        batch: 4,
        size: 32,
        out: common::scratch::dir("cache", "run"),
        ..Default::default()
    };
    weight_cache::release_prepared();
    let mut t = lieposenet::run::Trainer::new(cfg, false).unwrap();
    t.evaluate().unwrap();
    assert!(
        weight_cache::prepared_bytes() > 0,
        "evaluation prepared no weights"
    );
    drop(t);
    assert_eq!(
        weight_cache::prepared_bytes(),
        0,
        "the trainer's prepared weights outlived it"
    );
}
