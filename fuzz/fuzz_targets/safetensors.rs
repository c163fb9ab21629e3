//! Arbitrary bytes as a safetensors state dict and as a checkpoint.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = lieposenet::io::parse_safetensors_bytes(data, "fuzz.safetensors");
    let _ = lieposenet::io::Checkpoint::from_bytes(data, "fuzz.ckpt");
});
