//! COLMAP's binary model parsers (images.bin, cameras.bin): valid poses, or errors naming the file and byte; no allocation the file's size does not back.
//! The body is `lieposenet::fuzzing::colmap_bin`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run colmap_bin fuzz/corpus/colmap_bin fuzz/seeds/colmap_bin` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::colmap_bin(data));
