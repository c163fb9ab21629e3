//! The split-file parser (`TrainSplit.txt`): distinct sequence numbers, or an error naming
//! the file.
//! The body is `lieposenet::fuzzing::split_file`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run split_file fuzz/corpus/split_file fuzz/seeds/split_file` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::split_file(data));
