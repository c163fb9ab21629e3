//! Arbitrary bytes as a `.pth` (both global policies) and through `load_weights`' format
//! detection: errors name the file; no panic, no runaway allocation.
//! The body is `lieposenet::fuzzing::pth`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run pth fuzz/corpus/pth fuzz/seeds/pth` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::pth(data));
