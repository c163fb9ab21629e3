//! Sync batch-norm's process-wide channel reducer is scoped: `ChannelReducerGuard` installs
//! one and puts the previous state back when dropped, so a finished data-parallel run leaves
//! nothing behind. In a binary of its own, one test (the reducer is process-wide).

mod common;
use common::{param, Rng};
use lieposenet::ops::{self, BatchNormParams, ChannelReducer, ChannelReducerGuard, Mode};
use lieposenet::{ParamStore, Tape, Tensor};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// A reducer for a run of one process (it leaves the sums as they are) that counts its calls.
fn counting() -> (ChannelReducer, Arc<AtomicUsize>) {
    let calls = Arc::new(AtomicUsize::new(0));
    let c = calls.clone();
    let r: ChannelReducer = Arc::new(move |_: &mut [f64]| {
        c.fetch_add(1, Ordering::SeqCst);
    });
    (r, calls)
}

/// One training-mode batch-norm forward, plain and fused.
fn train_step(store: &mut ParamStore, p: BatchNormParams, x: &Tensor) {
    for fused in [false, true] {
        let mut t = Tape::new();
        let xv = t.input(x.clone());
        let _ = if fused {
            ops::batch_norm_relu(&mut t, store, xv, p, Mode::Train)
        } else {
            ops::batch_norm2d(&mut t, store, xv, p, Mode::Train)
        };
    }
}

#[test]
fn guard_installs_and_restores_the_reducer() {
    let mut rng = Rng::new(5);
    let c = 4;
    let mut store = ParamStore::new();
    let p = BatchNormParams {
        weight: param(&mut store, "bn.weight", Tensor::full(&[c], 1.0)),
        bias: param(&mut store, "bn.bias", Tensor::zeros(&[c])),
        running_mean: store.add("bn.running_mean", Tensor::zeros(&[c]), false),
        running_var: store.add("bn.running_var", Tensor::full(&[c], 1.0), false),
        momentum: 0.1,
        eps: 1e-5,
    };
    let x = rng.tensor(&[2, c, 3, 5], 1.0);
    assert!(!ops::channel_reducer_installed());

    let (outer, outer_calls) = counting();
    let (inner, inner_calls) = counting();
    {
        let _outer = ChannelReducerGuard::install(outer);
        assert!(ops::channel_reducer_installed());
        train_step(&mut store, p, &x);
        let seen = outer_calls.load(Ordering::SeqCst);
        assert!(seen > 0, "training batch-norm did not use the reducer");
        {
            // A nested guard replaces the reducer, and dropping it brings the outer one back.
            let _inner = ChannelReducerGuard::install(inner);
            train_step(&mut store, p, &x);
            assert!(inner_calls.load(Ordering::SeqCst) > 0);
            assert_eq!(outer_calls.load(Ordering::SeqCst), seen);
        }
        let inner_seen = inner_calls.load(Ordering::SeqCst);
        train_step(&mut store, p, &x);
        assert!(outer_calls.load(Ordering::SeqCst) > seen);
        assert_eq!(inner_calls.load(Ordering::SeqCst), inner_seen);
    }
    // Dropped: nothing is installed and nothing is called any more.
    assert!(!ops::channel_reducer_installed());
    let (o, i) = (
        outer_calls.load(Ordering::SeqCst),
        inner_calls.load(Ordering::SeqCst),
    );
    train_step(&mut store, p, &x);
    assert_eq!(outer_calls.load(Ordering::SeqCst), o);
    assert_eq!(inner_calls.load(Ordering::SeqCst), i);
}
