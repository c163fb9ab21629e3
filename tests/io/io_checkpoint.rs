//! safetensors read/write, checkpoints, atomic saves and `load_weights`' format detection.

use crate::common::io::*;
use crate::common::json_u64s;
use crate::common::scratch::Scratch;
use anyhow::anyhow;
use lieposenet::io::safetensors_io::safetensors_to_bytes;
use lieposenet::io::{
    load_pth, load_safetensors, load_weights, parse_safetensors_bytes, save_safetensors,
    write_atomic, Checkpoint,
};
use lieposenet::Tensor;
use std::collections::BTreeMap;

fn t(shape: &[usize], seed: u32) -> Tensor {
    let n: usize = shape.iter().product();
    // Distinct, non-round values (including negatives and tiny ones) to catch any rounding.
    let data = (0..n)
        .map(|i| ((i as f32 + 0.1) * (seed as f32 + 1.37)).sin() * 10f32.powi((i % 7) as i32 - 3))
        .collect();
    Tensor::new(shape, data).unwrap()
}

fn sample_checkpoint() -> Checkpoint {
    let model = vec![
        ("conv1.weight".to_string(), t(&[4, 3, 3, 3], 1)),
        ("bn1.running_var".to_string(), t(&[4], 2)),
        ("layer1.0.conv1.weight".to_string(), t(&[4, 4, 3, 3], 3)),
        ("layer1.10.bn1.bias".to_string(), t(&[4], 4)),
        ("layer1.2.bn1.bias".to_string(), t(&[4], 5)),
        ("fc.weight".to_string(), t(&[2, 4], 6)),
        ("pose_head.bias".to_string(), t(&[7], 7)),
        ("bn1.num_batches_tracked".to_string(), Tensor::scalar(12.0)),
    ];
    let loss_params = vec![
        ("loss.s_x".to_string(), Tensor::scalar(-3.0)),
        ("loss.s_q".to_string(), Tensor::scalar(0.0)),
    ];
    let trained = ["conv1.weight", "fc.weight", "pose_head.bias", "loss.s_x"];
    let shape_of = |n: &str| {
        model
            .iter()
            .chain(&loss_params)
            .find(|(k, _)| k == n)
            .unwrap()
            .1
            .shape()
            .to_vec()
    };
    let adam_m = trained
        .iter()
        .map(|n| (n.to_string(), t(&shape_of(n), 11)))
        .collect();
    let adam_v = trained
        .iter()
        .map(|n| (n.to_string(), t(&shape_of(n), 12)))
        .collect();
    let mut extra = BTreeMap::new();
    extra.insert("rng".to_string(), "0123456789abcdef".to_string());
    extra.insert("val_median_m".to_string(), "0.4321".to_string());
    Checkpoint {
        model,
        loss_params,
        adam_m,
        adam_v,
        novelty: vec![(
            "novelty.bank".into(),
            Tensor::from_vec(&[2, 3], vec![0.5, -1.0, 2.0, 0.0, 3.5, 1.25]),
        )],
        adam_step: 123_456_789_012,
        epoch: 42,
        config: serde_json::json!({"lr": 1e-4, "batch": 8, "loss": {"kind": "lie", "beta": 500}, "scene": "chess"}),
        extra,
    }
}

#[test]
fn safetensors_round_trip_keeps_order_values_and_metadata() {
    let dir = Scratch::new("st-rt");
    let p = dir.path("w.safetensors");
    let tensors = vec![
        ("z.last".to_string(), t(&[3, 2], 1)),
        ("a.first".to_string(), t(&[5], 2)),
        ("scalar".to_string(), Tensor::scalar(f32::MIN_POSITIVE)),
        ("empty".to_string(), Tensor::zeros(&[0, 4])),
    ];
    let mut meta = BTreeMap::new();
    meta.insert("note".to_string(), "héllo {json}".to_string());
    save_safetensors(&p, &tensors, &meta).unwrap();
    let (back, meta2) = load_safetensors(&p).unwrap();
    assert_eq!(back, tensors);
    assert_eq!(meta2, meta);
    // Same bytes from memory; the file is a plain state dict for load_weights.
    assert_eq!(
        safetensors_to_bytes(&tensors, &meta).unwrap(),
        std::fs::read(&p).unwrap()
    );
    assert_eq!(load_weights(&p).unwrap(), tensors);
    // Borrowed tensors work too, and a duplicate name is refused.
    let refs: Vec<(&str, &Tensor)> = vec![("a", &tensors[0].1), ("a", &tensors[1].1)];
    let e = save_safetensors(&p, &refs, &BTreeMap::new())
        .unwrap_err()
        .to_string();
    assert!(e.contains("twice"), "{e}");
    assert_eq!(
        load_safetensors(&p).unwrap().0,
        tensors,
        "failed save changed the file"
    );
}

#[test]
fn safetensors_from_python_fixture() {
    let (ts, meta) = load_safetensors(&fixture("resnet34_stem_layer1_io.safetensors")).unwrap();
    let names: Vec<&str> = ts.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names, ["x", "y"]);
    assert_eq!(ts[0].1.shape(), &[1, 3, 32, 32]);
    assert_eq!(ts[1].1.shape(), &[1, 64, 8, 8]);
    assert_eq!(meta["mode"], "eval");
}

/// A safetensors file written by hand with non-f32 dtypes, converted on load.
#[test]
fn safetensors_other_dtypes_convert() {
    let header = r#"{"h":{"dtype":"F16","shape":[2],"data_offsets":[0,4]},"b":{"dtype":"BF16","shape":[1],"data_offsets":[4,6]},"d":{"dtype":"F64","shape":[1],"data_offsets":[6,14]},"i":{"dtype":"I64","shape":[1],"data_offsets":[14,22]}}"#;
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend(header.as_bytes());
    bytes.extend([0x00, 0x3c, 0x00, 0xc0]); // f16 1.0, -2.0
    bytes.extend([0x40, 0x40]); // bf16 3.0
    bytes.extend(0.1f64.to_le_bytes());
    bytes.extend((-9i64).to_le_bytes());
    let (ts, _) = parse_safetensors_bytes(&bytes, "mixed.safetensors").unwrap();
    let m: BTreeMap<_, _> = ts.into_iter().collect();
    assert_eq!(m["h"].data(), &[1.0, -2.0]);
    assert_eq!(m["b"].data(), &[3.0]);
    assert_eq!(m["d"].data(), &[0.1f64 as f32]);
    assert_eq!(m["i"].data(), &[-9.0]);
}

#[test]
fn bad_safetensors_name_the_file() {
    let dir = Scratch::new("st-bad");
    let good = std::fs::read(fixture("dtypes_expected.safetensors")).unwrap();
    let check = |name: &str, bytes: &[u8], want: &str| {
        let p = dir.path(name);
        std::fs::write(&p, bytes).unwrap();
        let e = load_safetensors(&p).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(want), "{name}: {e}");
        let e = load_weights(&p).unwrap_err().to_string();
        assert!(e.contains(name), "load_weights {name}: {e}");
    };
    check("trunc.safetensors", &good[..good.len() - 10], "truncated");
    check("trunc_header.safetensors", &good[..40], "truncated");
    check("tiny.safetensors", &good[..5], "");
    check("empty.safetensors", b"", "");
    // Header claims more data than present: grow one tensor's end offset.
    let n = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&good[8..8 + n]).unwrap();
    let grown: Vec<u8> = {
        let v: serde_json::Value = serde_json::from_str(header).unwrap();
        let mut v = v.as_object().unwrap().clone();
        let (last_name, last_end) = v
            .iter()
            .filter(|(k, _)| k.as_str() != "__metadata__")
            .map(|(k, t)| (k.clone(), t["data_offsets"][1].as_u64().unwrap()))
            .max_by_key(|(_, e)| *e)
            .unwrap();
        let info = v.get_mut(&last_name).unwrap();
        let shape = json_u64s(&info["shape"]);
        let start = info["data_offsets"][0].as_u64().unwrap();
        let extra = 4 * shape.iter().skip(1).product::<u64>().max(1);
        let mut s2 = shape.clone();
        if s2.is_empty() {
            s2.push(1);
        }
        s2[0] += 1;
        info["shape"] = serde_json::json!(s2);
        info["data_offsets"] = serde_json::json!([start, last_end + extra]);
        let h = serde_json::to_vec(&serde_json::Value::Object(v)).unwrap();
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend(h);
        out.extend(&good[8 + n..]);
        out
    };
    check("claims_more.safetensors", &grown, "claims");
    check(
        "garbage.safetensors",
        b"\x05\x00\x00\x00\x00\x00\x00\x00{oops",
        "JSON",
    );
    let e = load_safetensors(&dir.path("absent.safetensors"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("absent.safetensors"), "{e}");
}

/// `sample_checkpoint()` saved as `ck.safetensors` in a new scratch folder `name`: the folder,
/// the file and the checkpoint.
fn saved_checkpoint(name: &str) -> (Scratch, std::path::PathBuf, Checkpoint) {
    let dir = Scratch::new(name);
    let p = dir.path("ck.safetensors");
    let ck = sample_checkpoint();
    ck.save(&p).unwrap();
    (dir, p, ck)
}

#[test]
fn checkpoint_round_trip_is_exact() {
    let (_dir, p, ck) = saved_checkpoint("ck-rt");
    let back = Checkpoint::load(&p).unwrap();
    assert_eq!(back, ck);
    // Bitwise, not just ==.
    for ((_, a), (_, b)) in back.model.iter().zip(&ck.model) {
        assert!(a
            .data()
            .iter()
            .zip(b.data())
            .all(|(x, y)| x.to_bits() == y.to_bits()));
    }
    // load_weights on a checkpoint returns the model tensors, in order.
    assert_eq!(load_weights(&p).unwrap(), ck.model);
    // The file is ordinary safetensors with prefixed names.
    let (raw, meta) = load_safetensors(&p).unwrap();
    assert_eq!(raw[0].0, "model.conv1.weight");
    assert!(raw.iter().any(|(n, _)| n == "adam.m.loss.s_x"));
    assert_eq!(meta["format"], "lieposenet-checkpoint");
    assert_eq!(meta["epoch"], "42");
}

#[test]
fn checkpoint_validation() {
    let dir = Scratch::new("ck-val");
    let p = dir.path("ck.safetensors");
    let mut ck = sample_checkpoint();
    ck.adam_m[0].1 = t(&[1], 1);
    let e = ck.save(&p).unwrap_err().to_string();
    assert!(
        e.contains("ck.safetensors") && e.contains("adam.m entry `conv1.weight` has shape"),
        "{e}"
    );
    let mut ck = sample_checkpoint();
    ck.loss_params[0].0 = "s_x".into();
    assert!(ck
        .save(&p)
        .unwrap_err()
        .to_string()
        .contains("does not start with `loss.`"));
    let mut ck = sample_checkpoint();
    ck.adam_v.pop();
    assert!(ck
        .save(&p)
        .unwrap_err()
        .to_string()
        .contains("different parameters"));
    assert!(!p.exists(), "a refused save must not create the file");
    // A plain safetensors state dict is not a checkpoint.
    save_safetensors(&p, &[("w", t(&[2], 1))], &BTreeMap::new()).unwrap();
    let e = Checkpoint::load(&p).unwrap_err().to_string();
    assert!(
        e.contains("ck.safetensors") && e.contains("`format`"),
        "{e}"
    );
    // A future format version is refused by name.
    let mut meta = BTreeMap::new();
    for (k, v) in [
        ("format", "lieposenet-checkpoint"),
        ("format_version", "9"),
        ("epoch", "1"),
        ("adam_step", "1"),
        ("config", "{}"),
        ("extra", "{}"),
    ] {
        meta.insert(k.to_string(), v.to_string());
    }
    save_safetensors(&p, &[("model.w", t(&[2], 1))], &meta).unwrap();
    let e = Checkpoint::load(&p).unwrap_err().to_string();
    assert!(e.contains("version `9`"), "{e}");
}

#[test]
fn failed_atomic_save_leaves_previous_checkpoint_intact() {
    let (dir, p, ck) = saved_checkpoint("ck-atomic");
    let before = std::fs::read(&p).unwrap();

    // A write that fails half way through (as a full disk would).
    let e = write_atomic(&p, |w| {
        w.write_all(&before[..before.len() / 2])?;
        Err(anyhow!("simulated I/O failure"))
    })
    .unwrap_err();
    let e = e.to_string();
    assert!(
        e.contains("ck.safetensors") && e.contains("simulated I/O failure"),
        "{e}"
    );
    assert_eq!(std::fs::read(&p).unwrap(), before);
    assert_eq!(Checkpoint::load(&p).unwrap(), ck);
    // No temporary file is left behind.
    let leftovers: Vec<_> = std::fs::read_dir(&dir.0)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers, vec![std::ffi::OsString::from("ck.safetensors")]);

    // The target's parent is a file: nothing can be created; the real checkpoint is untouched.
    let bogus = p.join("nested.safetensors");
    let e = ck.save(&bogus).unwrap_err();
    let e = e.to_string();
    assert!(
        e.contains("nested.safetensors") && e.contains("cannot create"),
        "{e}"
    );
    assert_eq!(std::fs::read(&p).unwrap(), before);

    // The target is a directory: the rename fails and the temporary file is cleaned up.
    let d = dir.path("adir");
    std::fs::create_dir(&d).unwrap();
    std::fs::write(d.join("keep"), b"x").unwrap();
    assert!(ck.save(&d).is_err());
    assert!(d.join("keep").exists());
    let leftovers = std::fs::read_dir(&dir.0)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".tmp")
        })
        .count();
    assert_eq!(leftovers, 0);

    // And a successful save replaces the old file completely.
    let mut ck2 = sample_checkpoint();
    ck2.epoch = 43;
    ck2.model.truncate(2);
    ck2.adam_m.retain(|(n, _)| n == "conv1.weight");
    ck2.adam_v.retain(|(n, _)| n == "conv1.weight");
    ck2.save(&p).unwrap();
    assert_eq!(Checkpoint::load(&p).unwrap(), ck2);
}

#[test]
fn load_weights_decides_by_content_not_extension() {
    let dir = Scratch::new("lw");
    // A .pth saved under a .safetensors name, and the other way round.
    let pth = dir.path("really_a_pth.safetensors");
    std::fs::copy(fixture("nested.pth"), &pth).unwrap();
    assert_eq!(
        load_weights(&pth).unwrap(),
        load_pth(&fixture("nested.pth")).unwrap()
    );
    let st = dir.path("really_safetensors.pth");
    std::fs::copy(fixture("nested_expected.safetensors"), &st).unwrap();
    let (want, _) = load_safetensors(&fixture("nested_expected.safetensors")).unwrap();
    assert_eq!(load_weights(&st).unwrap(), want);
    let junk = dir.path("junk.bin");
    std::fs::write(&junk, b"\x00\x01\x02\x03\x04\x05\x06\x07\x08\x09").unwrap();
    let e = load_weights(&junk).unwrap_err().to_string();
    assert!(e.contains("junk.bin") && e.contains("neither"), "{e}");
    let e = load_weights(&dir.path("none.pth")).unwrap_err().to_string();
    assert!(e.contains("none.pth"), "{e}");
}
