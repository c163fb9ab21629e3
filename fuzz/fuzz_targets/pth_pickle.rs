//! Arbitrary bytes as the `data.pkl` of an otherwise valid torch.save archive with two small
//! storages, so the fuzzer reaches the pickle interpreter and the tensor builder directly
//! instead of stopping at the zip's CRC check.
//! The body is `lieposenet::fuzzing::pth_pickle`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run pth_pickle fuzz/corpus/pth_pickle fuzz/seeds/pth_pickle` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::pth_pickle(data));
