//! Hostile files: huge tensor claims in `.pth` and safetensors headers, views multiplying one
//! `.pth` storage, a `.pth` entry deflating ~1000:1, and frame headers claiming huge pictures
//! are refused before anything of that size is allocated (a counting allocator measures the
//! peak), and a `.pth` whose pickle names globals outside a state dict (`os.system`,
//! `builtins.eval`) is refused by name unless the caller allows them. Every test holds the
//! binary's turn from start to end, so no test's set-up allocates inside another's measurement.

mod common;

use common::alloc::{turn, Counting};
use common::io::*;
use lieposenet::io::{
    parse_pth_bytes, parse_pth_bytes_with, parse_safetensors_bytes, parse_weights_bytes,
    Checkpoint, Globals,
};

#[global_allocator]
static A: Counting = Counting;

/// A safetensors file whose header claims tensor `w` of `shape` at `offsets`, followed by
/// `data_len` bytes.
fn safetensors_claiming(shape: &[u64], offsets: (u64, u64), data_len: usize) -> Vec<u8> {
    let hdr = format!(
        r#"{{"w":{{"dtype":"F32","shape":{shape:?},"data_offsets":[{},{}]}}}}"#,
        offsets.0, offsets.1
    );
    let mut b = (hdr.len() as u64).to_le_bytes().to_vec();
    b.extend(hdr.as_bytes());
    b.extend(vec![0u8; data_len]);
    b
}

const MIB: usize = 1 << 20;

#[test]
fn safetensors_huge_claims_allocate_nothing_of_that_size() {
    let turn = turn();
    let cases: Vec<(Vec<u8>, &str)> = vec![
        // 1 GiB of f32 claimed, 64 bytes present.
        (
            safetensors_claiming(&[1 << 28], (0, 1 << 30), 64),
            "the header claims 1073741824 bytes of tensor data but the file holds 64",
        ),
        // Shape and offsets disagree (4 GiB shape, 16-byte range).
        (safetensors_claiming(&[1 << 30], (0, 16), 16), "safetensors"),
        // A shape whose element count overflows.
        (
            safetensors_claiming(&[1 << 62, 1 << 62], (0, 16), 16),
            "safetensors",
        ),
    ];
    for (i, (bytes, want)) in cases.iter().enumerate() {
        let name = format!("huge{i}.safetensors");
        let (r, peak) = turn.peak_during(|| parse_safetensors_bytes(bytes, &name));
        let e = format!("{:#}", r.unwrap_err());
        assert!(e.starts_with(&name), "{e}");
        assert!(e.contains(want), "{e}");
        assert!(peak < MIB, "case {i}: peak {peak} bytes for a refused file");
        // The checkpoint and the generic weight readers refuse it the same way.
        let (r, peak) = turn.peak_during(|| Checkpoint::from_bytes(bytes, &name));
        assert!(r.is_err() && peak < MIB, "checkpoint case {i}: peak {peak}");
        let (r, peak) = turn.peak_during(|| parse_weights_bytes(bytes, &name));
        assert!(r.is_err() && peak < MIB, "weights case {i}: peak {peak}");
    }
    // A header length field of 2^60.
    let mut b = (1u64 << 60).to_le_bytes().to_vec();
    b.extend(b"{}");
    let (r, peak) = turn.peak_during(|| parse_safetensors_bytes(&b, "len.safetensors"));
    let e = r.unwrap_err().to_string();
    assert!(e.starts_with("len.safetensors: "), "{e}");
    assert!(peak < MIB, "peak {peak}");
}

#[test]
fn pth_huge_claims_allocate_nothing_of_that_size() {
    let turn = turn();
    let vals = [1.0f32; 4];
    // (size, stride, storage numel): 1 GiB tensors over a 16-byte storage.
    let cases: [(&[u64], &[u64], u64, &str); 3] = [
        (&[1 << 28], &[1], 1 << 28, "too short"),
        (&[1 << 28], &[1], 4, "storage too short"),
        (&[1 << 14, 1 << 14], &[0, 0], 4, "overlapping views"),
    ];
    for (i, (size, stride, numel, want)) in cases.into_iter().enumerate() {
        let pkl = state_dict_pickle(&[Entry::w(numel, size, stride)]);
        let z = pth_archive("archive", pkl, &[("0", f32_bytes(&vals))], Some("little"));
        let name = format!("huge{i}.pth");
        let (r, peak) = turn.peak_during(|| parse_pth_bytes(&z, &name));
        let e = r.unwrap_err().to_string();
        assert!(e.starts_with(&name) && e.contains(want), "{e}");
        assert!(peak < MIB, "case {i}: peak {peak} bytes for a refused file");
    }
}

#[test]
fn pth_views_sharing_one_storage_cannot_multiply_it() {
    let turn = turn();
    // 400 tensors that each view the whole of one 2.4 MB storage: decoded one by one they would
    // take 400 × 2.4 MB. Two views of a storage (tied weights) are fine, a third is refused.
    const N: u64 = 600_000;
    let names: Vec<String> = (0..400).map(|i| format!("w{i}")).collect();
    let views: Vec<Entry> = names
        .iter()
        .map(|n| Entry {
            name: n,
            ..Entry::w(N, &[N], &[1])
        })
        .collect();
    let storage = f32_bytes(&vec![0.5f32; N as usize]);
    let archive = |k: usize| {
        let pkl = state_dict_pickle(&views[..k]);
        pth_archive("archive", pkl, &[("0", storage.clone())], Some("little"))
    };
    let tied = parse_pth_bytes(&archive(2), "tied.pth").unwrap();
    assert_eq!(tied.len(), 2);
    assert!(tied.iter().all(|(_, t)| t.len() == N as usize));
    let z = archive(400);
    let (r, peak) = turn.peak_during(|| parse_pth_bytes(&z, "shared.pth"));
    let e = r.unwrap_err().to_string();
    assert!(
        e.starts_with("shared.pth") && e.contains("w2") && e.contains("views sharing a storage"),
        "{e}"
    );
    assert!(
        peak < 8 * z.len(),
        "peak {peak} bytes for a {}-byte file",
        z.len()
    );
}

/// [`pth_archive`]'s layout with every entry deflated (torch.save stores them).
fn deflated_pth(pkl: Vec<u8>, storage: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .compression_level(Some(9));
    for (name, data) in [
        ("archive/data.pkl", &pkl[..]),
        ("archive/byteorder", b"little"),
        ("archive/data/0", storage),
        ("archive/version", b"3\n"),
    ] {
        w.start_file(name, opts).unwrap();
        w.write_all(data).unwrap();
    }
    w.finish().unwrap().into_inner()
}

#[test]
fn pth_deflate_expanding_past_the_file_size_is_refused_before_inflating() {
    let turn = turn();
    // A 100 MB storage of zeros deflates ~1000:1, inside deflate's own 1032:1 limit, to a
    // file of ~100 kB whose tensor is no larger than its storage: only the bound on what the
    // entries inflate to, against the file's size, refuses it.
    const N: u64 = 25_000_000;
    let pkl = state_dict_pickle(&[Entry::w(N, &[N], &[1])]);
    let z = deflated_pth(pkl.clone(), &vec![0u8; 4 * N as usize]);
    assert!(z.len() < 200_000, "{} bytes", z.len());
    let (r, peak) = turn.peak_during(|| parse_pth_bytes(&z, "bomb.pth"));
    let e = r.unwrap_err().to_string();
    assert!(
        e.starts_with("bomb.pth: storage `0` of tensor `w`: archive/data/0: its 100000000 bytes")
            && e.contains(&format!("8× the file's {} bytes", z.len()))
            && e.contains("torch.save stores entries uncompressed"),
        "{e}"
    );
    eprintln!(
        "a {}-byte .pth inflating to 100 MB: refused at a {peak}-byte peak",
        z.len()
    );
    assert!(peak < MIB, "peak {peak} bytes for a refused file");
    // Ordinary weights deflate by little and still load, deflated or not.
    let mut rng = common::Rng::new(3);
    let vals: Vec<f32> = (0..4096).map(|_| rng.uniform()).collect();
    let pkl = state_dict_pickle(&[Entry::w(4096, &[64, 64], &[64, 1])]);
    let got = parse_pth_bytes(&deflated_pth(pkl, &f32_bytes(&vals)), "w.pth").unwrap();
    assert_eq!(got[0].1.data(), &vals[..]);
}

/// A state dict with tensor `w` and, beside it, `hook = os.system("echo pwned")` (GLOBAL) and
/// `calc = builtins.eval("1+1")` (STACK_GLOBAL), the way a malicious `torch.save` would hold them.
fn pickle_with_foreign_globals() -> Vec<u8> {
    let mut p = state_dict_pickle(&[Entry::w(4, &[4], &[1])]);
    assert_eq!(p.split_off(p.len() - 2), b"u.");
    let s = |p: &mut Vec<u8>, s: &str| {
        p.push(b'X');
        p.extend((s.len() as u32).to_le_bytes());
        p.extend(s.as_bytes());
    };
    s(&mut p, "hook");
    p.extend(b"cos\nsystem\n(");
    s(&mut p, "echo pwned");
    p.extend(b"tR");
    s(&mut p, "calc");
    s(&mut p, "builtins");
    s(&mut p, "eval");
    p.push(0x93); // STACK_GLOBAL
    p.push(b'(');
    s(&mut p, "1+1");
    p.extend(b"tR");
    p.extend(b"u.");
    p
}

#[test]
fn pickle_globals_outside_a_state_dict_are_refused_by_name() {
    // Held for the whole test: its allocations must not land in another test's measurement.
    let _turn = turn();
    let vals = [1.0f32, 2.0, 3.0, 4.0];
    let z = pth_archive(
        "archive",
        pickle_with_foreign_globals(),
        &[("0", f32_bytes(&vals))],
        Some("little"),
    );
    let e = parse_pth_bytes(&z, "evil.pth").unwrap_err().to_string();
    assert!(
        e.starts_with(
            "evil.pth: archive/data.pkl names 2 globals that a state dict does not need: \
             os.system, builtins.eval. Nothing was executed"
        ),
        "{e}"
    );
    assert!(e.contains("--allow-pickle-globals"), "{e}");
    let e = parse_weights_bytes(&z, "evil.pth").unwrap_err().to_string();
    assert!(e.contains("os.system, builtins.eval"), "{e}");
    // Allowed: the tensors are read, the foreign objects stay inert and are skipped.
    let got = parse_pth_bytes_with(&z, "evil.pth", None, Globals::Any).unwrap();
    assert_eq!(got.len(), 1);
    assert_eq!(got[0].0, "w");
    assert_eq!(got[0].1.data(), &vals);
    // Real torch.save files name only state-dict globals and load by default.
    for f in [
        "dtypes.pth",
        "module.pth",
        "nested.pth",
        "resnet34_stem_layer1.pth",
    ] {
        let bytes = std::fs::read(fixture(f)).unwrap();
        parse_pth_bytes(&bytes, f).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
}

/// A PNG claiming `w` × `h` RGB pixels: its header chunk, one small data chunk, the end.
fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    let mut header = w.to_be_bytes().to_vec();
    header.extend(h.to_be_bytes());
    header.extend([8, 2, 0, 0, 0]); // 8-bit RGB, deflate, no interlace
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    for (kind, data) in [
        (b"IHDR", header),
        (b"IDAT", vec![0x78, 0x9c, 0x03, 0x00]),
        (b"IEND", vec![]),
    ] {
        let mut chunk = kind.to_vec();
        chunk.extend(&data);
        png.extend((data.len() as u32).to_be_bytes());
        png.extend(&chunk);
        png.extend(crc32fast::hash(&chunk).to_be_bytes());
    }
    png
}

#[test]
fn an_image_header_claiming_a_huge_frame_is_refused_before_decoding() {
    let turn = turn();
    use lieposenet::data::transform::decode_image_bytes;
    let path = std::path::Path::new("scene/seq-01/frame-000000.color.png");
    for (w, h) in [(60000, 60000), (20000, 8), (16384, 16384)] {
        let bytes = png_claiming(w, h);
        let (r, peak) = turn.peak_during(|| decode_image_bytes(&bytes, path));
        let e = r.unwrap_err().to_string();
        assert!(e.starts_with(&path.display().to_string()), "{e}");
        assert!(e.contains(&format!("claims {w}×{h} pixels")), "{e}");
        assert!(peak < MIB, "{w}×{h}: peak {peak} bytes for a refused frame");
    }
    // A frame within the limits still decodes.
    let mut ok = Vec::new();
    image::RgbImage::from_pixel(3, 2, image::Rgb([10, 20, 30]))
        .write_to(&mut std::io::Cursor::new(&mut ok), image::ImageFormat::Png)
        .unwrap();
    let img = decode_image_bytes(&ok, path).unwrap();
    assert_eq!(
        (img.width(), img.height(), img.get_pixel(2, 1).0),
        (3, 2, [10, 20, 30])
    );
}
