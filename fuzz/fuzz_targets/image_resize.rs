//! Image decode (PNG / JPEG) + torchvision-style resize + normalisation. The first byte picks
//! the target size (1..=64); pictures declaring more than 4 M pixels in or out are skipped
//! before decoding, so the fuzzer's memory limit measures our code, not the picture's size.
//! The body is `lieposenet::fuzzing::image_resize`, which `tests/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run image_resize fuzz/corpus/image_resize fuzz/seeds/image_resize` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::image_resize(data));
