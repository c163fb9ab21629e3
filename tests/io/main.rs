//! Weight and checkpoint files: `.pth` and safetensors parsing, checkpoints, malformed input
//! and the fuzz corpora replayed.
//!
//! The hostile-input tests that measure peak heap use are in `tests/io_hostile.rs`, a binary of
//! their own (they install a counting global allocator).
//!
//! One test binary for the area (each binary costs a link); the files are its modules.

#[path = "../common/mod.rs"]
mod common;

mod fuzz_replay;
mod io_checkpoint;
mod io_pth;
mod io_robustness;
