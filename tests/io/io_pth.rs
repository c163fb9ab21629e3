//! `.pth` import: fixtures written by PyTorch load with exactly the values PyTorch holds, and
//! every kind of bad input gives an error naming the file.

use crate::common::io::*;
use crate::common::scratch::Scratch;
use lieposenet::io::{
    load_pth, load_pth_key, load_safetensors, parse_pth_bytes, parse_pth_bytes_key,
};
use lieposenet::Tensor;
use std::collections::HashMap;

fn as_map(v: Vec<(String, Tensor)>) -> HashMap<String, Tensor> {
    v.into_iter().collect()
}

/// `X.pth` against `X_expected.safetensors`, bit for bit (NaN-free fixtures).
fn check_against_expected(stem: &str) -> Vec<(String, Tensor)> {
    let got = load_pth(&fixture(&format!("{stem}.pth"))).unwrap();
    let (want, _) = load_safetensors(&fixture(&format!("{stem}_expected.safetensors"))).unwrap();
    assert_eq!(got.len(), want.len(), "{stem}: tensor count");
    let got_map = as_map(got.clone());
    for (name, w) in &want {
        let g = got_map
            .get(name)
            .unwrap_or_else(|| panic!("{stem}: missing `{name}`"));
        assert_eq!(g.shape(), w.shape(), "{stem}: shape of `{name}`");
        let gb: Vec<u32> = g.data().iter().map(|v| v.to_bits()).collect();
        let wb: Vec<u32> = w.data().iter().map(|v| v.to_bits()).collect();
        assert_eq!(gb, wb, "{stem}: values of `{name}`");
    }
    got
}

/// `check_against_expected`, and the tensors come in the file in `order`.
fn check_in_order(stem: &str, order: &[&str]) -> Vec<(String, Tensor)> {
    let got = check_against_expected(stem);
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, order, "{stem}: tensor order");
    got
}

#[test]
fn dtypes_views_and_strides_match_pytorch() {
    // File order is the OrderedDict's insertion order.
    let got = check_in_order(
        "dtypes",
        &[
            "f32",
            "f16",
            "bf16",
            "f64",
            "i64",
            "i32",
            "u8",
            "bool",
            "scalar",
            "num_batches_tracked",
            "empty",
            "transposed",
            "view_a",
            "view_b",
        ],
    );
    let m = as_map(got);
    // Spot checks independent of the expected file.
    assert_eq!(m["i64"].data(), &[0.0, 1.0, -7.0, 123456.0]);
    assert_eq!(m["u8"].data(), &[0.0, 1.0, 200.0, 255.0]);
    assert_eq!(m["bool"].data(), &[1.0, 0.0, 1.0]);
    assert_eq!(m["scalar"].shape(), &[] as &[usize]);
    assert_eq!(m["scalar"].data(), &[2.5]);
    assert_eq!(m["num_batches_tracked"].data(), &[17.0]);
    assert_eq!(m["empty"].shape(), &[0, 3]);
    assert_eq!(m["f16"].data()[8], 65504.0);
    assert_eq!(m["f16"].data()[13], f32::NEG_INFINITY);
    assert_eq!(m["transposed"].shape(), &[5, 3]);
    // base = arange(15).reshape(3,5) * 0.5; transposed[i][j] = base[j][i].
    for i in 0..5 {
        for j in 0..3 {
            assert_eq!(m["transposed"].data()[i * 3 + j], (j * 5 + i) as f32 * 0.5);
        }
    }
    assert_eq!(m["view_b"].shape(), &[3, 2]);
}

#[test]
fn module_state_dict_with_metadata_attribute() {
    check_in_order(
        "module",
        &[
            "0.weight",
            "0.bias",
            "1.weight",
            "1.bias",
            "1.running_mean",
            "1.running_var",
            "1.num_batches_tracked",
            "2.weight",
            "2.bias",
        ],
    );
}

#[test]
fn nested_state_dict_auto_and_by_key() {
    let auto = check_against_expected("nested");
    let by_key = load_pth_key(&fixture("nested.pth"), "state_dict").unwrap();
    assert_eq!(auto, by_key);
    assert_eq!(auto[0].0, "layer.weight");
    let e = load_pth_key(&fixture("nested.pth"), "nope")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("nested.pth") && e.contains("`nope`") && e.contains("`state_dict`"),
        "{e}"
    );
    let e = load_pth_key(&fixture("nested.pth"), "optimizer")
        .unwrap_err()
        .to_string();
    assert!(e.contains("no tensors"), "{e}");
    let e = load_pth_key(&fixture("nested.pth"), "epoch")
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a dict"), "{e}");
    // Top level: tensors are only nested, so the explicit empty path finds none.
    let e = load_pth_key(&fixture("nested.pth"), "")
        .unwrap_err()
        .to_string();
    assert!(e.contains("no tensors"), "{e}");
}

#[test]
fn resnet34_stem_and_layer1_match_probe() {
    let got = load_pth(&fixture("resnet34_stem_layer1.pth")).unwrap();
    let (probe, meta) =
        load_safetensors(&fixture("resnet34_stem_layer1_probe.safetensors")).unwrap();
    let probe = as_map(probe);
    let order: Vec<&str> = meta["order"].split(',').collect();
    let names: Vec<&str> = got.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, order);
    assert_eq!(names.len(), 42);
    assert_eq!(names[0], "conv1.weight");
    for (name, t) in &got {
        let d = t.data();
        assert_eq!(
            &d[..d.len().min(16)],
            probe[&format!("{name}.head")].data(),
            "{name} head"
        );
        assert_eq!(
            &d[d.len().saturating_sub(16)..],
            probe[&format!("{name}.tail")].data(),
            "{name} tail"
        );
        let want: f64 = meta[&format!("sum.{name}")].parse().unwrap();
        let sum: f64 = d.iter().map(|&v| v as f64).sum();
        assert!(
            (sum - want).abs() <= 1e-9 * want.abs().max(1.0),
            "{name}: sum {sum} vs {want}"
        );
    }
    let m = as_map(got);
    assert_eq!(m["conv1.weight"].shape(), &[64, 3, 7, 7]);
    assert_eq!(m["layer1.2.conv2.weight"].shape(), &[64, 64, 3, 3]);
    assert_eq!(m["layer1.0.bn2.num_batches_tracked"].data(), &[3.0]);
}

#[test]
fn synthetic_archives_folder_byteorder_and_string_storage_type() {
    let vals = [1.0f32, -2.0, 3.5, 4.25, 5.0, 6.0];
    let entries = [
        Entry {
            name: "a",
            class_as_string: true,
            key: "7",
            ..Entry::w(6, &[2, 3], &[3, 1])
        },
        // A view with an offset into the same storage, strided.
        Entry {
            name: "b",
            key: "7",
            offset: 1,
            ..Entry::w(6, &[2], &[3])
        },
    ];
    let pkl = state_dict_pickle(&entries);
    let le = pth_archive(
        "resnet34-b627a593",
        pkl.clone(),
        &[("7", f32_bytes(&vals))],
        Some("little"),
    );
    let got = parse_pth_bytes(&le, "le.pth").unwrap();
    assert_eq!(got[0].1.data(), &vals);
    assert_eq!(got[1].1.data(), &[-2.0, 5.0]);
    let be_data: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
    let be = pth_archive("archive", pkl.clone(), &[("7", be_data)], Some("big"));
    assert_eq!(parse_pth_bytes(&be, "be.pth").unwrap(), got);
    // No byteorder file (older torch): little-endian.
    let old = pth_archive("x", pkl, &[("7", f32_bytes(&vals))], None);
    assert_eq!(parse_pth_bytes(&old, "old.pth").unwrap(), got);
}

fn err_of(bytes: &[u8], name: &str) -> String {
    let e = parse_pth_bytes(bytes, name).unwrap_err().to_string();
    assert!(e.contains(name), "error does not name the file: {e}");
    e
}

#[test]
fn bad_files_name_the_file() {
    let dir = Scratch::new("pth-bad");
    let missing = dir.path("missing.pth");
    let e = load_pth(&missing).unwrap_err().to_string();
    assert!(e.contains("missing.pth"), "{e}");

    let empty = dir.path("empty.pth");
    std::fs::write(&empty, b"").unwrap();
    let e = load_pth(&empty).unwrap_err().to_string();
    assert!(e.contains("empty.pth") && e.contains("empty"), "{e}");

    let full = std::fs::read(fixture("resnet34_stem_layer1.pth")).unwrap();
    let cut = dir.path("cut.pth");
    std::fs::write(&cut, &full[..full.len() / 2]).unwrap();
    let e = load_pth(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.pth") && e.contains("zip"), "{e}");

    let garbage = dir.path("garbage.pth");
    std::fs::write(&garbage, b"this is not a checkpoint at all\n").unwrap();
    let e = load_pth(&garbage).unwrap_err().to_string();
    assert!(e.contains("garbage.pth") && e.contains("not a zip"), "{e}");

    let e = err_of(b"PK\x03\x04 and then nothing", "pk.pth");
    assert!(e.contains("zip"), "{e}");
}

#[test]
fn structural_errors_are_specific() {
    let good = std::fs::read(fixture("dtypes.pth")).unwrap();

    let no_pkl = rezip(&good, |n, d| (!n.ends_with("data.pkl")).then_some(d));
    let e = err_of(&no_pkl, "nopkl.pth");
    assert!(e.contains("no data.pkl"), "{e}");

    let no_storage = rezip(&good, |n, d| (n != "dtypes/data/0").then_some(d));
    let e = err_of(&no_storage, "nostorage.pth");
    assert!(
        e.contains("storage `0`") && e.contains("missing") && e.contains("`f32`"),
        "{e}"
    );

    let short = rezip(&good, |n, d| {
        Some(if n == "dtypes/data/0" {
            d[..20].to_vec()
        } else {
            d
        })
    });
    let e = err_of(&short, "short.pth");
    assert!(e.contains("too short"), "{e}");

    // A pickle opcode we do not run (INST) right after PROTO.
    let inst = rezip(&good, |n, d| {
        Some(if n.ends_with("data.pkl") {
            [&d[..2], b"i".as_slice(), &d[2..]].concat()
        } else {
            d
        })
    });
    let e = err_of(&inst, "inst.pth");
    assert!(
        e.contains("unsupported pickle opcode 0x69 (INST) at byte 2"),
        "{e}"
    );

    let cut_pkl = rezip(&good, |n, d| {
        Some(if n.ends_with("data.pkl") {
            d[..d.len() / 2].to_vec()
        } else {
            d
        })
    });
    let e = err_of(&cut_pkl, "cutpkl.pth");
    assert!(e.contains("data.pkl"), "{e}");

    // Pre-1.6 files start with torch's magic number as a pickled LONG1.
    let legacy = [
        0x80u8, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19, b'.',
    ];
    let e = err_of(&legacy, "legacy.pth");
    assert!(e.contains("legacy"), "{e}");
}

#[test]
fn view_reaching_past_storage_is_an_error() {
    let vals = [0.0f32; 6];
    let pkl = state_dict_pickle(&[Entry {
        name: "layer1.0.conv1.weight",
        offset: 2,
        ..Entry::w(6, &[2, 3], &[3, 1])
    }]);
    let z = pth_archive("archive", pkl, &[("0", f32_bytes(&vals))], Some("little"));
    let e = err_of(&z, "past.pth");
    assert!(
        e.contains("storage too short for tensor `layer1.0.conv1.weight`"),
        "{e}"
    );
}

#[test]
fn hostile_sizes_allocate_nothing() {
    let vals = [1.0f32; 4];
    let cases: [(&[u64], &[u64], u64, &str); 4] = [
        (&[1 << 40], &[1], 4, "storage too short"), // far more elements than the storage
        (&[1 << 33, 1 << 33], &[0, 0], 4, "overflows"), // size product overflows
        (&[1 << 30], &[0], 4, "overlapping views"), // broadcast view of a 4-element storage
        (&[2], &[u64::MAX / 2], 4, "storage too short"), // a huge stride
    ];
    for (i, (size, stride, numel, want)) in cases.into_iter().enumerate() {
        let pkl = state_dict_pickle(&[Entry::w(numel, size, stride)]);
        let z = pth_archive("archive", pkl, &[("0", f32_bytes(&vals))], Some("little"));
        let e = err_of(&z, &format!("hostile{i}.pth"));
        assert!(e.contains(want), "{e}");
    }
    // A size-1 dim may carry any stride: it never moves through the storage.
    let pkl = state_dict_pickle(&[Entry::w(4, &[1, 4], &[u64::MAX >> 1, 1])]);
    let z = pth_archive("archive", pkl, &[("0", f32_bytes(&vals))], Some("little"));
    assert_eq!(parse_pth_bytes(&z, "size1.pth").unwrap()[0].1.data(), &vals);
    // A storage that claims more elements than its bytes hold.
    let pkl = state_dict_pickle(&[Entry::w(1 << 50, &[4], &[1])]);
    let z = pth_archive("archive", pkl, &[("0", f32_bytes(&vals))], Some("little"));
    assert!(err_of(&z, "bignumel.pth").contains("too short"));
    // Unsupported storage dtypes are reported with their class.
    let pkl = state_dict_pickle(&[Entry {
        name: "c",
        storage_class: "ComplexFloatStorage",
        ..Entry::w(2, &[2], &[1])
    }]);
    let z = pth_archive("archive", pkl, &[("0", f32_bytes(&vals))], Some("little"));
    assert!(err_of(&z, "complex.pth").contains("torch.ComplexFloatStorage"));
}

#[test]
fn explicit_key_paths() {
    let bytes = std::fs::read(fixture("nested.pth")).unwrap();
    let a = parse_pth_bytes_key(&bytes, "n.pth", Some("state_dict")).unwrap();
    let b = parse_pth_bytes_key(&bytes, "n.pth", Some("/state_dict/")).unwrap();
    assert_eq!(a, b);
    let e = parse_pth_bytes_key(&bytes, "n.pth", Some("state_dict/layer.weight"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a dict"), "{e}");
}
