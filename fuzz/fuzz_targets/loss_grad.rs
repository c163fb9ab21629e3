//! Every pose loss's `value_and_grad` on arbitrary floats. Byte 0 picks the loss; then per
//! image K outputs and a target (t, q) as f32; leftover floats become the loss parameters.
//! Never panics; with moderate inputs (|x| ≤ 20, quaternion outputs of norm ≥ 1e-3, |t| ≤ 1e3)
//! the value and every gradient are finite.
//! The body is `lieposenet::fuzzing::loss_grad`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run loss_grad fuzz/corpus/loss_grad fuzz/seeds/loss_grad` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::loss_grad(data));
