//! The tape frees memory: a counting global allocator measures the real peak heap use of a
//! forward + backward through a deep stack, and of an inference-mode forward.

use lieposenet::ops::{self, conv2d::ConvCfg};
use lieposenet::{ParamId, ParamStore, Tape, Tensor, Var};

mod common;

use common::alloc::{Counting, Meter};

#[global_allocator]
static A: Counting = Counting;

const N: usize = 2;
const C: usize = 8;
const S: usize = 64;
const DEPTH: usize = 24;
const ACT: usize = N * C * S * S * 4; // bytes of one activation

fn stack(store: &mut ParamStore) -> Vec<lieposenet::ParamId> {
    (0..DEPTH)
        .map(|i| {
            let w: Vec<f32> = (0..C * C * 9)
                .map(|j| ((j * 7 + i) % 13) as f32 * 0.01 - 0.06)
                .collect();
            store.add(
                &format!("c{i}.weight"),
                Tensor::from_vec(&[C, C, 3, 3], w),
                true,
            )
        })
        .collect()
}

fn forward(tape: &mut Tape, store: &ParamStore, ws: &[lieposenet::ParamId]) -> lieposenet::Var {
    let x = tape.input(Tensor::full(&[N, C, S, S], 0.5));
    let mut v = x;
    for &w in ws {
        v = ops::conv2d(tape, store, v, w, ConvCfg::new(1, 1));
        v = ops::relu(tape, v);
    }
    v
}

/// Takes the allocator's turn, builds the stack's weights, then measures from there on: a
/// tape from `new_tape` and the stack's forward pass on it. Returns the meter, the weights
/// (store and ids, for the caller to keep alive), the tape and its output.
fn measured_forward(new_tape: fn() -> Tape) -> (Meter, ParamStore, Vec<ParamId>, Tape, Var) {
    let mut m = Meter::start();
    let mut store = ParamStore::new();
    let ws = stack(&mut store);
    m.restart();
    let mut tape = new_tape();
    let y = forward(&mut tape, &store, &ws);
    (m, store, ws, tape, y)
}

#[test]
fn training_peak_is_bounded_by_saved_activations() {
    let (m, store, _ws, mut tape, y) = measured_forward(Tape::new);
    let after_forward = m.live();
    let grads = tape.backward(y, Tensor::full(&[N, C, S, S], 1.0), &store);
    let peak = m.peak();
    // Each layer must keep one activation (its conv input = the previous ReLU's output, which
    // the ReLU also reads); the ReLU runs in place on the conv output, so nothing else stays.
    let must_keep = (DEPTH + 1) * ACT;
    assert!(
        after_forward <= must_keep + ACT,
        "after forward the tape holds {after_forward} B, expected ≤ {} B",
        must_keep + ACT
    );
    // Backward adds a few transient buffers (dy, dx, packed panels) and the weight gradients;
    // the convolution kernels add scratch per worker thread (Winograd's block buffers are capped
    // at BLOCK_BUDGET floats each), how much depending on how many workers took part.
    let weight_grads = DEPTH * C * C * 9 * 4;
    let kernel_scratch =
        rayon::current_num_threads() * lieposenet_kernels::winograd::BLOCK_BUDGET * 4;
    assert!(
        peak <= must_keep + 4 * ACT + weight_grads + kernel_scratch + (1 << 20),
        "peak {peak} B exceeds the bound"
    );
    // Everything the sweep saved is gone; only the parameter gradients remain.
    drop(grads);
    assert_eq!(tape.live_values(), 0, "saved values left after backward");
    assert!(tape.live_bytes() == 0);
}

#[test]
fn inference_keeps_no_activations() {
    let (m, _store, _ws, tape, y) = measured_forward(Tape::inference);
    let peak = m.peak();
    // Only the op being computed: its input, its output and kernel scratch.
    assert!(
        peak <= 3 * ACT + (1 << 20),
        "inference peak {peak} B for a {ACT} B activation"
    );
    assert_eq!(tape.live_values(), 1, "only the output should be alive");
    assert_eq!(tape.value(&y).len() * 4, ACT);
}
