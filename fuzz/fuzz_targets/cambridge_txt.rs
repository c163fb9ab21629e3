//! The Cambridge Landmarks split-file parser (dataset_train.txt): image lines with distinct names and valid poses, or an error naming the file.
//! The body is `lieposenet::fuzzing::cambridge_txt`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run cambridge_txt fuzz/corpus/cambridge_txt fuzz/seeds/cambridge_txt` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::cambridge_txt(data));
