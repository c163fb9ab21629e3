//! Arbitrary bytes as the `data.pkl` of an otherwise valid torch.save archive with two small
//! storages, so the fuzzer reaches the pickle interpreter and the tensor builder directly
//! instead of stopping at the zip's CRC check.
#![no_main]

use libfuzzer_sys::fuzz_target;
use std::io::{Cursor, Write};

fn archive(pkl: &[u8]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let storage0: Vec<u8> = (0..16u32).flat_map(|i| (i as f32).to_le_bytes()).collect();
    let entries: [(&str, &[u8]); 4] = [
        ("archive/data.pkl", pkl),
        ("archive/byteorder", b"little"),
        ("archive/data/0", &storage0),
        ("archive/data/1", &[1, 2, 3, 4, 5, 6, 7, 8]),
    ];
    for (name, bytes) in entries {
        w.start_file(name, opts).expect("in-memory zip");
        w.write_all(bytes).expect("in-memory zip");
    }
    w.finish().expect("in-memory zip").into_inner()
}

fuzz_target!(|data: &[u8]| {
    let _ = lieposenet::io::parse_pth_bytes(&archive(data), "fuzz.pth");
});
