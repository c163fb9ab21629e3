//! The 7-Scenes pose-file parser: any input either fails with a message or yields a finite
//! rigid pose.
//! The body is `lieposenet::fuzzing::pose_txt`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run pose_txt fuzz/corpus/pose_txt fuzz/seeds/pose_txt` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::pose_txt(data));
