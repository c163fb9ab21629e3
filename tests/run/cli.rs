//! The command line end to end on a tiny scene: synth → train → eval → predict → report, and
//! clear errors for bad input.

use crate::common::{json_f64s, scratch};

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_lieposenet"))
}

/// Runs the command line in `cwd` (also for the other end-to-end modules of this binary).
pub(crate) fn run(args: &[&str], cwd: &Path) -> Output {
    bin()
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("run lieposenet")
}

/// The output of a run that must succeed, or a failure showing both streams.
pub(crate) fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "failed: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).to_string()
}

/// `synth` of a small scene (64×48, 16 frames a recording) into `d/scene`.
pub(crate) fn synth_small(d: &Path) {
    ok(&run(
        &[
            "synth", "--out", "scene", "--width", "64", "--height", "48", "--frames", "16",
        ],
        d,
    ));
}

fn tmp(name: &str) -> PathBuf {
    scratch::dir("cli", name)
}

#[test]
fn synth_train_eval_predict_report() {
    let d = tmp("flow");
    synth_small(&d);
    assert!(d.join("scene/seq-01/frame-000000.color.png").is_file());
    assert!(d.join("scene/seq-01/frame-000000.pose.txt").is_file());
    let train = [
        "train", "--data", "scene", "--loss", "lie-full", "--arch", "resnet18", "--hidden", "64",
        "--size", "32", "--batch", "8", "--epochs", "1", "--out", "runs/a", "--quiet",
    ];
    let out = ok(&run(&train, &d));
    assert!(out.contains("epoch  1"), "{out}");
    assert!(d.join("runs/a/checkpoint.safetensors").is_file());
    // Resume with a larger budget continues at epoch 2.
    let mut more = train.to_vec();
    more[14] = "2";
    more.push("--resume");
    let out = ok(&run(&more, &d));
    assert!(
        out.contains("resuming") || out.contains("epoch  2"),
        "{out}"
    );
    assert!(
        !out.contains("epoch  1 "),
        "resume retrained epoch 1: {out}"
    );

    let table = ok(&run(&["eval", "runs/a"], &d));
    assert!(
        table.contains("| Scene |") && table.contains("**Average**"),
        "{table}"
    );
    assert!(table.contains("| scene |"), "{table}");
    // The table's numbers are the medians the training run recorded after its last epoch.
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("runs/a/metrics.json")).unwrap())
            .unwrap();
    let last = m["epochs"].as_array().unwrap().last().unwrap().clone();
    let sc = &last["scenes"]["scene"];
    let (t, r) = (sc[0].as_f64().unwrap(), sc[1].as_f64().unwrap());
    // (A result no better than the constant predictor carries a "(≥ const)" flag after it.)
    let row = format!("| scene | {t:.2} m, {r:.2}°");
    assert!(table.contains(&row), "want {row} in\n{table}");
    let (t, r) = (
        last["median_t_m"].as_f64().unwrap(),
        last["median_r_deg"].as_f64().unwrap(),
    );
    assert!(
        table.contains(&format!("| **Average** | **{t:.2} m, {r:.2}°")),
        "{table}"
    );

    let j = ok(&run(
        &[
            "predict",
            "--checkpoint",
            "runs/a",
            "scene/seq-03/frame-000000.color.png",
        ],
        &d,
    ));
    let v: serde_json::Value = serde_json::from_str(&j).unwrap();
    let p = &v[0];
    assert_eq!(p["translation"].as_array().unwrap().len(), 3);
    let q = json_f64s(&p["quaternion_wxyz"]);
    assert!((q.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-6);
    assert_eq!(p["covariance_rho_phi"].as_array().unwrap().len(), 6);
    // …and they are what a forward pass of the restored network gives, here in the test.
    let mut r = lieposenet::run::restore(&d.join("runs/a")).unwrap();
    let img =
        lieposenet::data::transform::decode_image(&d.join("scene/seq-03/frame-000000.color.png"))
            .unwrap();
    let img = lieposenet::data::transform::resize_shorter(img, Some(32));
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut x = vec![0.0f32; 3 * h * w];
    lieposenet::data::transform::normalize_into(&img, &mut x);
    let y = r
        .net
        .predict(lieposenet::Tensor::from_vec(&[1, 3, h, w], x));
    let want = r.loss.predict(y.data());
    let got_t = json_f64s(&p["translation"]);
    for i in 0..3 {
        assert!(
            (got_t[i] - want.t[i]).abs() <= 1e-6 * (1.0 + want.t[i].abs()),
            "t {got_t:?} vs {:?}",
            want.t
        );
    }
    for i in 0..4 {
        assert!((q[i] - want.q[i]).abs() <= 1e-6, "q {q:?} vs {:?}", want.q);
    }
    // Not a constant: another frame predicts another pose.
    let mut img2 = vec![0.0f32; 3 * h * w];
    let other =
        lieposenet::data::transform::decode_image(&d.join("scene/seq-03/frame-000008.color.png"))
            .unwrap();
    lieposenet::data::transform::normalize_into(
        &lieposenet::data::transform::resize_shorter(other, Some(32)),
        &mut img2,
    );
    let y2 = r
        .net
        .predict(lieposenet::Tensor::from_vec(&[1, 3, h, w], img2));
    assert_ne!(y.data(), y2.data(), "the network ignores its input");

    let r = ok(&run(&["report", "runs/a", "--out", "rep"], &d));
    assert!(r.contains("wrote"), "{r}");
    assert!(d.join("rep/fig4_rotation_vs_epoch.png").is_file());
}

#[test]
fn seeds_baseline_and_export() {
    let d = tmp("seeds");
    synth_small(&d);
    let out = ok(&run(
        &[
            "train", "--data", "scene", "--loss", "lie-l1", "--arch", "resnet18", "--hidden", "64",
            "--size", "32", "--batch", "8", "--epochs", "2", "--seeds", "0,1", "--out", "runs/s",
            "--quiet",
        ],
        &d,
    ));
    // The constant predictor is printed before training and beside the final result.
    assert!(out.contains("constant mean-pose predictor"), "{out}");
    assert!(out.contains("vs constant predictor"), "{out}");
    assert!(out.contains("== seed 1"), "{out}");
    // Per-epoch mean ± std over the two seeds, with the constant as the last column.
    assert!(out.contains("| s | 2 |") && out.contains(" ± "), "{out}");
    let m: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(d.join("runs/s/seed-1/metrics.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(m["config"]["seed"], 1);
    assert!(m["constant_baseline"]["median_t_m"].as_f64().unwrap() > 0.0);

    let table = ok(&run(&["eval", "runs/s/seed-0", "runs/s/seed-1"], &d));
    assert!(
        table.contains("2 seeds") && table.contains(" ± "),
        "{table}"
    );
    assert!(table.contains("constant (mean training pose)"), "{table}");
    let r = ok(&run(
        &["report", "runs/s/seed-0", "runs/s/seed-1", "--out", "rep"],
        &d,
    ));
    assert!(r.contains("| s | 2 |"), "{r}");

    // Export: the checkpoint's network, plain torchvision names, nothing else.
    ok(&run(
        &["export", "runs/s/seed-0", "--out", "model.safetensors"],
        &d,
    ));
    let (exported, meta) = lieposenet::io::load_safetensors(&d.join("model.safetensors")).unwrap();
    let ckpt =
        lieposenet::io::Checkpoint::load(&d.join("runs/s/seed-0/checkpoint.safetensors")).unwrap();
    assert_eq!(exported.len(), ckpt.model.len());
    for ((n, t), (n2, t2)) in exported.iter().zip(&ckpt.model) {
        assert_eq!(n, n2);
        assert_eq!(t.data(), t2.data(), "{n}");
    }
    for name in [
        "conv1.weight",
        "layer4.1.bn2.running_var",
        "fc.weight",
        "pose_head.bias",
    ] {
        assert!(exported.iter().any(|(n, _)| n == name), "{name} missing");
    }
    assert!(exported.iter().all(|(n, _)| !n.starts_with("model.")
        && !n.starts_with("loss.")
        && !n.starts_with("adam.")));
    assert_eq!(meta.get("outputs").map(String::as_str), Some("7"));

    // The same as a PyTorch `.pth`, read back by our own reader: every tensor bit for bit.
    let o = ok(&run(&["export", "runs/s/seed-0", "--out", "model.pth"], &d));
    assert!(o.contains("model.pth"), "{o}");
    let pth = lieposenet::io::load_pth(&d.join("model.pth")).unwrap();
    assert_eq!(pth.len(), ckpt.model.len());
    for ((n, t), (n2, t2)) in pth.iter().zip(&ckpt.model) {
        assert_eq!(n, n2);
        assert_eq!(t.shape(), t2.shape(), "{n}");
        let bits =
            |t: &lieposenet::Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(t), bits(t2), "{n}");
    }

    // Any other extension: an error naming the file and the formats, and no file.
    for name in ["model.onnx", "model"] {
        let o = run(&["export", "runs/s/seed-0", "--out", name], &d);
        assert!(!o.status.success(), "{name}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            e.contains(name) && e.contains(".safetensors or .pth"),
            "{name}: {e}"
        );
        assert!(!d.join(name).exists(), "{name}");
    }
}

#[test]
fn bad_input_gives_a_clear_error() {
    let d = tmp("bad");
    let o = run(&["train", "--data", "nowhere", "--epochs", "1"], &d);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("nowhere"), "error should name the folder: {e}");
    std::fs::write(d.join("ckpt.safetensors"), b"not a checkpoint").unwrap();
    let o = run(
        &["predict", "--checkpoint", "ckpt.safetensors", "x.png"],
        &d,
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("ckpt.safetensors"), "{e}");
    // The built-in scene has its own size and seed: asking for another one with it is refused.
    for (flag, value) in [("--width", "64"), ("--seed", "3")] {
        let o = run(&["synth", "--built-in", flag, value, "--out", "scene"], &d);
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("--built-in") && e.contains(flag), "{e}");
        assert!(!d.join("scene").exists());
    }
    // A Student-t calibration needs positive degrees of freedom, and a calibration to apply to.
    for (args, want) in [
        (
            &[
                "eval",
                "--uncertainty",
                "--calibrate",
                "--tail-dof",
                "0",
                "r",
            ][..],
            "expected positive degrees of freedom or `gaussian`, got `0`",
        ),
        (
            &["eval", "--uncertainty", "--tail-dof", "12", "r"][..],
            "--calibrate",
        ),
    ] {
        let o = run(args, &d);
        assert!(!o.status.success(), "{args:?}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            e.contains("--tail-dof") && e.contains(want),
            "{args:?}: {e}"
        );
    }
}
