//! Arbitrary bytes as a safetensors state dict: an error names the file; a success holds
//! tensors whose data match their shapes.
//! The body is `lieposenet::fuzzing::safetensors`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run safetensors fuzz/corpus/safetensors fuzz/seeds/safetensors` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::safetensors(data));
