//! Image decode (PNG / JPEG) + torchvision-style resize + normalisation, and the DCT-scaled JPEG
//! decoder on its own. The first byte picks the target size (1..=64) and the scale; pictures declaring more than 1 M pixels in, or 256 k out, are
//! skipped before decoding, so the fuzzer's time and memory limits measure our code, not the
//! picture's size (a 9×39431 JPEG resized to 17×74480 took 10 s under ASan on a loaded machine).
//! The body is `lieposenet::fuzzing::image_resize`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run image_resize fuzz/corpus/image_resize fuzz/seeds/image_resize` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // `decode_image_bytes` turns a panic inside the third-party decoders into an error naming the
    // file (catch_unwind); libfuzzer-sys's panic hook would abort before the unwind got there.
    // This hook only prints: a panic that escapes still aborts at the fuzzer's FFI boundary.
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| std::panic::set_hook(Box::new(|info| eprintln!("{info}"))));
    lieposenet::fuzzing::image_resize(data)
});
