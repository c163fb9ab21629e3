//! The training-checkpoint reader: an error names the file; a checkpoint that loads is
//! self-consistent and serialises and reloads to the same value, bit for bit.
//! The body is `lieposenet::fuzzing::checkpoint`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run checkpoint fuzz/corpus/checkpoint fuzz/seeds/checkpoint` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::checkpoint(data));
