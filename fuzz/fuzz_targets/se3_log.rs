//! SE(3)/SO(3) log on arbitrary f64s: never panics; on any real rigid transform it is finite,
//! |φ| ≤ π, its Jacobian is finite, and exp(log T) = T.
//! The body is `lieposenet::fuzzing::se3_log`, which `tests/io/fuzz_replay.rs` also runs on the corpus.
//! Run: `cargo +nightly fuzz run se3_log fuzz/corpus/se3_log fuzz/seeds/se3_log` from the repository root.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| lieposenet::fuzzing::se3_log(data));
