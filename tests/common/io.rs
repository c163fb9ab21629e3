//! Helpers for the weight-file tests: fixture paths, zip surgery and a tiny writer of
//! torch-style state-dict pickles.

use std::io::{Cursor, Read, Write};
use std::path::{Path, PathBuf};

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/pth")
        .join(name)
}

/// All entries of a zip archive, in order.
pub fn unzip(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut z = zip::ZipArchive::new(Cursor::new(bytes)).unwrap();
    (0..z.len())
        .map(|i| {
            let mut f = z.by_index(i).unwrap();
            let mut v = Vec::new();
            f.read_to_end(&mut v).unwrap();
            (f.name().to_string(), v)
        })
        .collect()
}

/// A stored (uncompressed) zip of `entries`, as torch.save writes.
pub fn make_zip(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// Rewrites a zip: `edit` maps each (name, data) to a replacement, or None to drop it.
pub fn rezip(bytes: &[u8], edit: impl Fn(&str, Vec<u8>) -> Option<Vec<u8>>) -> Vec<u8> {
    let entries: Vec<_> = unzip(bytes)
        .into_iter()
        .filter_map(|(n, d)| edit(&n, d).map(|d| (n, d)))
        .collect();
    make_zip(&entries)
}

/// One tensor entry for [`state_dict_pickle`].
pub struct Entry<'a> {
    pub name: &'a str,
    pub storage_class: &'a str,
    /// Give the storage type as a string ('torch.FloatStorage') instead of a GLOBAL.
    pub class_as_string: bool,
    pub key: &'a str,
    pub numel: u64,
    pub offset: u64,
    pub size: &'a [u64],
    pub stride: &'a [u64],
}

impl<'a> Entry<'a> {
    /// The plainest entry: float tensor `w` over storage `0`, from its start.
    pub fn w(numel: u64, size: &'a [u64], stride: &'a [u64]) -> Entry<'a> {
        Entry {
            name: "w",
            storage_class: "FloatStorage",
            class_as_string: false,
            key: "0",
            numel,
            offset: 0,
            size,
            stride,
        }
    }
}

fn put_str(p: &mut Vec<u8>, s: &str) {
    p.push(b'X');
    p.extend((s.len() as u32).to_le_bytes());
    p.extend(s.as_bytes());
}

fn put_int(p: &mut Vec<u8>, v: u64) {
    // LONG1 with 8 bytes covers every value we need, hostile ones included.
    p.extend([0x8a, 8]);
    p.extend(v.to_le_bytes());
}

/// A protocol-2 pickle of an OrderedDict of tensors, opcode for opcode as torch writes it.
pub fn state_dict_pickle(entries: &[Entry]) -> Vec<u8> {
    let mut p = vec![0x80, 2];
    p.extend(b"ccollections\nOrderedDict\n)R(");
    for e in entries {
        put_str(&mut p, e.name);
        p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n((");
        put_str(&mut p, "storage");
        if e.class_as_string {
            put_str(&mut p, &format!("torch.{}", e.storage_class));
        } else {
            p.extend(format!("ctorch\n{}\n", e.storage_class).as_bytes());
        }
        put_str(&mut p, e.key);
        put_str(&mut p, "cpu");
        put_int(&mut p, e.numel);
        p.extend(b"tQ");
        put_int(&mut p, e.offset);
        p.push(b'(');
        for &s in e.size {
            put_int(&mut p, s);
        }
        p.extend(b"t(");
        for &s in e.stride {
            put_int(&mut p, s);
        }
        p.extend(b"t\x89ccollections\nOrderedDict\n)RtR");
    }
    p.extend(b"u.");
    p
}

/// A torch.save-style archive under `folder/` with the given pickle, storages and byte order.
pub fn pth_archive(
    folder: &str,
    pkl: Vec<u8>,
    storages: &[(&str, Vec<u8>)],
    byteorder: Option<&str>,
) -> Vec<u8> {
    let mut entries = vec![(format!("{folder}/data.pkl"), pkl)];
    if let Some(b) = byteorder {
        entries.push((format!("{folder}/byteorder"), b.as_bytes().to_vec()));
    }
    for (k, d) in storages {
        entries.push((format!("{folder}/data/{k}"), d.clone()));
    }
    entries.push((format!("{folder}/version"), b"3\n".to_vec()));
    make_zip(&entries)
}

pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}
