//! COLMAP's text model parsers (images.txt, cameras.txt): valid poses and cameras, or errors naming the file and line.
//! The body is `lieposenet::fuzzing::colmap_txt`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run colmap_txt fuzz/corpus/colmap_txt fuzz/seeds/colmap_txt` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::colmap_txt(data));
