//! `--precision bf16` end to end, in child processes (the precision is per process): a run
//! trained in bf16 records it, resumes in it, and differs from the same run in fp32; its
//! fp32 checkpoint evaluates and predicts in either precision; a path without bf16
//! instructions is refused naming what is missing, before anything is written.

use super::cli::{ok, synth_small};
use crate::common::scratch;
use std::path::Path;
use std::process::Command;

/// On a CPU without AVX512-BF16 the portable emulation must be asked for.
fn env_for_bf16(c: &mut Command) -> &mut Command {
    if !lieposenet_kernels::bf16::Bf16Path::Avx512Bf16.supported() {
        c.env("LIEPOSENET_ISA", "portable");
    }
    c
}

fn lp(args: &[&str], cwd: &Path) -> std::process::Output {
    env_for_bf16(&mut Command::new(env!("CARGO_BIN_EXE_lieposenet")))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("run lieposenet")
}

fn metrics(d: &Path, run: &str) -> serde_json::Value {
    let path = d.join(run).join("metrics.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn losses(d: &Path, run: &str) -> Vec<f64> {
    metrics(d, run)["epochs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["train_loss"].as_f64().unwrap())
        .collect()
}

fn precision_of(d: &Path, run: &str) -> String {
    metrics(d, run)["config"]["precision"]
        .as_str()
        .unwrap()
        .to_string()
}

/// The small network every training here uses.
const SMALL_NET: [&str; 6] = ["--arch", "resnet18", "--hidden", "64", "--size", "32"];

#[test]
fn bf16_trains_resumes_and_its_checkpoint_serves_both_precisions() {
    let d = scratch::dir("bf16", "flow");
    synth_small(&d);
    let train = |out: &str, precision: &str, epochs: &str, resume: bool| {
        let mut a = vec!["train", "--data", "scene"];
        a.extend(SMALL_NET);
        a.extend([
            "--batch",
            "8",
            "--epochs",
            epochs,
            "--out",
            out,
            "--quiet",
            "--precision",
            precision,
        ]);
        if resume {
            a.push("--resume");
        }
        ok(&lp(&a, &d))
    };
    train("runs/bf", "bf16", "1", false);
    train("runs/fp", "fp32", "1", false);
    assert_eq!(precision_of(&d, "runs/bf"), "bf16");
    assert_eq!(precision_of(&d, "runs/fp"), "fp32");
    // The same run, seed and data: only the arithmetic differs, so the losses do.
    let (lb, lf) = (losses(&d, "runs/bf"), losses(&d, "runs/fp"));
    assert_ne!(
        lb, lf,
        "bf16 and fp32 runs recorded the same loss: bf16 was not used"
    );
    let rel = (lb[0] - lf[0]).abs() / lf[0].abs();
    assert!(rel < 0.05, "bf16 loss {lb:?} far from fp32's {lf:?}");
    // Resumed without --precision: the run keeps its own (the stored configuration's).
    let out = train("runs/bf", "fp32", "2", true);
    assert!(out.contains("epoch  2"), "{out}");
    assert_eq!(precision_of(&d, "runs/bf"), "bf16");
    assert_eq!(losses(&d, "runs/bf")[0], lb[0], "resume rewrote epoch 1");
    // The checkpoint is fp32 and evaluates in either precision.
    for p in ["fp32", "bf16"] {
        let table = ok(&lp(&["eval", "runs/bf", "--precision", p], &d));
        assert!(table.contains("**Average**"), "{p}: {table}");
        let j = ok(&lp(
            &[
                "predict",
                "--checkpoint",
                "runs/bf",
                "--precision",
                p,
                "scene/seq-03/frame-000000.color.png",
            ],
            &d,
        ));
        let v: serde_json::Value = serde_json::from_str(&j).unwrap();
        assert_eq!(v[0]["translation"].as_array().unwrap().len(), 3, "{p}: {j}");
    }
}

#[test]
fn bf16_without_bf16_instructions_is_refused_naming_the_feature() {
    if !(cfg!(target_arch = "x86_64") && lieposenet_kernels::micro::Isa::Avx2.supported()) {
        eprintln!("no AVX2 path to force here: skipped");
        return;
    }
    let d = scratch::dir("bf16", "refused");
    synth_small(&d);
    let o = Command::new(env!("CARGO_BIN_EXE_lieposenet"))
        .args(["train", "--data", "scene"])
        .args(SMALL_NET)
        .args(["--epochs", "1", "--out", "runs/x", "--precision", "bf16"])
        .env("LIEPOSENET_ISA", "avx2")
        .current_dir(&d)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "bf16 ran on a forced AVX2 path");
    assert!(
        err.contains("--precision bf16") && err.contains("LIEPOSENET_ISA=avx2"),
        "{err}"
    );
    assert!(
        err.contains("LIEPOSENET_ISA=portable"),
        "the way out is named: {err}"
    );
    assert!(
        !d.join("runs").exists(),
        "a refused run left its folder behind"
    );
    // Where the CPU itself lacks the instructions, the message names the feature instead.
    if !lieposenet_kernels::bf16::Bf16Path::Avx512Bf16.supported() {
        let o = Command::new(env!("CARGO_BIN_EXE_lieposenet"))
            .args([
                "bench",
                "--size",
                "32",
                "43",
                "--batch",
                "1",
                "--steps",
                "1",
                "--precision",
                "bf16",
            ])
            .current_dir(&d)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("avx512_bf16"), "{err}");
    }
}
