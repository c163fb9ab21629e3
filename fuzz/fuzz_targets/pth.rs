//! Arbitrary bytes as a `.pth` file, and through `load_weights`' format detection: errors are
//! fine, panics and runaway allocations are not.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = lieposenet::io::parse_pth_bytes(data, "fuzz.pth");
    let _ = lieposenet::io::parse_pth_bytes_key(data, "fuzz.pth", Some("state_dict"));
    let _ = lieposenet::io::parse_weights_bytes(data, "fuzz.bin");
});
