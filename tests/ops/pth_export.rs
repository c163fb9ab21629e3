//! `lieposenet export --out model.pth` against PyTorch: a ResNet34 PoseNet with deterministic
//! weights is exported to `.pth`; `tests/fixtures/make_pth_export_fixture.py` loaded that file
//! with `torch.load(weights_only=True)` into `torchvision.models.resnet34()` plus the `fc` and
//! `pose_head` layers (`load_state_dict(strict=True)`), ran it in eval mode and stored what it
//! saw and computed in `tests/fixtures/pth/posenet_export_expected.safetensors`. Here the same
//! network is exported again and must give the very bytes PyTorch read, and our forward pass
//! must agree with PyTorch's outputs.
//!
//! Regenerate the fixture (after a deliberate change of the exporter's bytes) from the
//! repository root with `.venv-torch/bin/python tests/fixtures/make_pth_export_fixture.py`; it
//! runs the `#[ignore]`d `write_pytorch_fixture_inputs` below to get the files it loads.

use crate::common::scratch;

use crate::common::formula;
use lieposenet::io::Checkpoint;
use lieposenet::model::{Activation, PoseNet, PoseNetConfig};
use lieposenet::run::TrainConfig;
use lieposenet::Tensor;
use std::path::{Path, PathBuf};

/// The network: resnet34, `fc` 512→2048, ReLU, `pose_head` 2048→7 (the lie-l1 loss's outputs).
const ARCH: lieposenet::model::Arch = lieposenet::model::Arch::ResNet34;
const HIDDEN: usize = 2048;
const LOSS: lieposenet::loss::LossKind = lieposenet::loss::LossKind::LieL1;
const OUTPUTS: usize = 7;
/// The input batch, ImageNet-normalised-like values.
const INPUT: [usize; 4] = [2, 3, 64, 64];
/// Norm-wise relative tolerance on the outputs (max |ours − torch| / max |torch|); the fixture
/// records the measured value and PyTorch's own float32-vs-float64 deviation.
const TOL: f64 = 1e-4;

fn fixture_net() -> PoseNet {
    let cfg = PoseNetConfig {
        arch: ARCH,
        hidden: HIDDEN,
        activation: Activation::Relu,
        dropout: 0.0,
        outputs: OUTPUTS,
    };
    let mut net = PoseNet::new(&cfg, 0).unwrap();
    for (j, (_, p)) in net.params.iter_mut().enumerate() {
        p.value = formula(&p.name, p.value.shape(), j);
    }
    net
}

fn fixture_input() -> Tensor {
    let n: usize = INPUT.iter().product();
    let data = (0..n)
        .map(|i| {
            let q = ((i as u64 * i as u64) % 101) as f64;
            (2.0 * ((0.05 * i as f64 + 0.3) + 0.5 * q).sin()) as f32
        })
        .collect();
    Tensor::from_vec(&INPUT, data)
}

/// A checkpoint of the fixture network, as `train` would write it (no Adam state).
fn write_checkpoint(dir: &Path) -> PathBuf {
    let cfg = TrainConfig {
        loss: LOSS,
        arch: ARCH,
        hidden: HIDDEN,
        activation: Activation::Relu,
        dropout: 0.0,
        size: INPUT[2],
        ..TrainConfig::default()
    };
    let ck = Checkpoint {
        model: fixture_net().state_dict(),
        config: serde_json::to_value(&cfg).unwrap(),
        ..Default::default()
    };
    let path = dir.join("checkpoint.safetensors");
    ck.save(&path).unwrap();
    path
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.data().iter().map(|v| v.to_bits()).collect()
}

/// CRC-32 of the tensors' little-endian f32 bytes, concatenated in order (Python: chained
/// `zlib.crc32` over `t.numpy().tobytes()`).
fn tensors_crc(tensors: &[(String, Tensor)]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for (_, t) in tensors {
        let b: Vec<u8> = t.data().iter().flat_map(|v| v.to_le_bytes()).collect();
        h.update(&b);
    }
    h.finalize()
}

fn names_crc(tensors: &[(String, Tensor)]) -> u32 {
    let names: Vec<&str> = tensors.iter().map(|(n, _)| n.as_str()).collect();
    crc32fast::hash(names.join("\n").as_bytes())
}

/// Writes `posenet.pth` (through `eval::export`, as the CLI does) and `input.pth` into
/// `$LIEPOSENET_PTH_EXPORT_DIR` for the fixture script.
#[test]
#[ignore = "run by tests/fixtures/make_pth_export_fixture.py"]
fn write_pytorch_fixture_inputs() {
    let dir = PathBuf::from(
        std::env::var_os("LIEPOSENET_PTH_EXPORT_DIR").expect("set LIEPOSENET_PTH_EXPORT_DIR"),
    );
    let ckpt = write_checkpoint(&dir);
    lieposenet::run::export(&ckpt, &dir.join("posenet.pth")).unwrap();
    lieposenet::io::save_pth(&dir.join("input.pth"), &[("x", fixture_input())]).unwrap();
    std::fs::remove_file(ckpt).unwrap();
}

#[test]
fn pytorch_loads_our_pth_and_agrees() {
    let d = scratch::dir("pth", "torch");
    let ckpt = write_checkpoint(&d);
    let out = d.join("posenet.pth");
    let n = lieposenet::run::export(&ckpt, &out).unwrap();
    let sd = fixture_net().state_dict();
    assert_eq!(n, sd.len());

    // Our own reader gets the network back bit for bit, names and order included.
    let back = lieposenet::io::load_pth(&out).unwrap();
    assert_eq!(back.len(), sd.len());
    for ((n, t), (n2, t2)) in sd.iter().zip(&back) {
        assert_eq!(n, n2);
        assert_eq!(t.shape(), t2.shape(), "{n}");
        assert_eq!(bits(t), bits(t2), "{n}");
    }

    let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/pth/posenet_export_expected.safetensors");
    let (fix, meta) = lieposenet::io::load_safetensors(&fixture).unwrap();
    let m = |k: &str| -> u64 {
        meta.get(k)
            .unwrap_or_else(|| panic!("fixture metadata lacks {k}"))
            .parse()
            .unwrap()
    };
    // The file is byte for byte the one PyTorch loaded when the fixture was made.
    let bytes = std::fs::read(&out).unwrap();
    assert_eq!(
        (bytes.len() as u64, crc32fast::hash(&bytes) as u64),
        (m("pth_bytes"), m("pth_crc32")),
        "the exporter's bytes changed since PyTorch checked them; rerun \
         tests/fixtures/make_pth_export_fixture.py"
    );
    // What torch.load gave: the same names in the same order, the same float32 bits.
    assert_eq!(m("tensors"), sd.len() as u64);
    assert_eq!(names_crc(&sd) as u64, m("names_crc32"));
    assert_eq!(tensors_crc(&sd) as u64, m("tensors_crc32"));
    let x = fixture_input();
    assert_eq!(
        tensors_crc(&[("x".into(), x.clone())]) as u64,
        m("x_crc32"),
        "input"
    );

    // The restored run predicts what torchvision's resnet34 + heads predicts in eval mode.
    let mut r = lieposenet::run::restore(&ckpt).unwrap();
    let y = r.net.predict(x);
    let want = &fix.iter().find(|(n, _)| n == "y").expect("y").1;
    assert_eq!(y.shape(), want.shape());
    let e = crate::common::rel_err(&y, want);
    eprintln!(
        "outputs vs PyTorch {}: relative error {e:.2e} (PyTorch f32 vs f64: {})",
        meta["torch"], meta["f32_vs_f64_rel"]
    );
    assert!(
        e <= TOL,
        "relative error {e:.2e} > {TOL:e}\n ours  {y:?}\n torch {want:?}"
    );
}

#[test]
fn unknown_extension_is_refused_before_anything_is_read_or_written() {
    let d = scratch::dir("pth", "ext");
    for name in ["model.onnx", "model.pt", "model", "model.pth.tmp"] {
        let out = d.join(name);
        // The run does not exist: the extension is checked first.
        let e = format!(
            "{:#}",
            lieposenet::run::export(&d.join("no-such-run"), &out).unwrap_err()
        );
        assert!(
            e.contains(&out.display().to_string()) && e.contains(".safetensors or .pth"),
            "{name}: {e}"
        );
        assert!(!out.exists(), "{name}");
    }
    for ok in ["m.pth", "m.PTH", "m.safetensors"] {
        assert!(
            lieposenet::run::ExportFormat::from_path(Path::new(ok)).is_ok(),
            "{ok}"
        );
    }
}
