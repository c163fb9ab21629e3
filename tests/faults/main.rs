//! Training under faults, through the command line on a tiny scene (48×36 frames, 24 train and
//! 12 test, ResNet18 with a 16-wide head at 32 px, batch 4: 6 steps an epoch; a checkpoint is
//! 134 MB):
//! - `kills`: SIGKILL at six planned moments (inside a step, a checkpoint write, evaluation,
//!   the end-of-epoch writes), each of which lands, then `--resume`: the same weights, optimiser
//!   state and metrics as an unbroken run, and after every kill the folder's checkpoint loads;
//!   a kill held inside a checkpoint write; a mid-epoch resume;
//! - `disk`: the disk filling up during a checkpoint (a small tmpfs, and `RLIMIT_FSIZE`), and a
//!   failing create, write, flush, fsync or rename (injected): the run stops naming the file and
//!   the step, the previous files are intact, and `--resume` ends like an unbroken run;
//! - `symlinks`: a linked run folder works like its target; a linked checkpoint or metrics file
//!   is replaced by the new file, never written through; a linked lock file is refused;
//! - here: a second run on the same `--out` is refused while the first holds it; a non-finite
//!   loss stops the run naming epoch, step and frames; `--skip-nonfinite` skips and counts it.

#[path = "../common/mod.rs"]
mod common;
mod disk;
mod kills;
mod symlinks;

use common::scratch;

use lieposenet::io::Checkpoint;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;

fn tmp(name: &str) -> PathBuf {
    scratch::dir("faults", name)
}

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_lieposenet"));
    c.env("LIEPOSENET_TRACE", "1");
    c
}

/// The tiny scene, rendered once per test binary.
fn scene() -> &'static PathBuf {
    static S: OnceLock<PathBuf> = OnceLock::new();
    S.get_or_init(|| {
        let d = tmp("scene");
        let o = bin()
            .args([
                "synth", "--width", "48", "--height", "36", "--frames", "12", "--out",
            ])
            .arg(&d)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        d
    })
}

fn train_args(data: &Path, out: &Path, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = [
        "train",
        "--arch",
        "resnet18",
        "--hidden",
        "16",
        "--size",
        "32",
        "--batch",
        "4",
        "--threads",
        "1",
        "--quiet",
        "--data",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.push(data.display().to_string());
    a.push("--out".into());
    a.push(out.display().to_string());
    a.extend(extra.iter().map(|s| s.to_string()));
    for (flag, default) in [("--epochs", "2"), ("--checkpoint-every", "2")] {
        if !extra.contains(&flag) {
            a.extend([flag.to_string(), default.to_string()]);
        }
    }
    a
}

fn train(data: &Path, out: &Path, extra: &[&str]) -> Output {
    bin().args(train_args(data, out, extra)).output().unwrap()
}

fn spawn_train(data: &Path, out: &Path, extra: &[&str]) -> Child {
    bin()
        .args(train_args(data, out, extra))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn assert_ok(o: &Output) {
    assert!(
        o.status.success(),
        "training failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// The run failed, with `want` in its standard error.
fn assert_fails_with(o: &Output, want: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains(want), "{err}");
}

/// Every tensor of a checkpoint by group and name, with its bits.
fn state(c: &Checkpoint) -> Vec<(String, Vec<usize>, Vec<u32>)> {
    let groups = [
        ("model", &c.model),
        ("loss", &c.loss_params),
        ("adam.m", &c.adam_m),
        ("adam.v", &c.adam_v),
    ];
    let mut v = Vec::new();
    for (g, list) in groups {
        for (n, t) in list.iter() {
            v.push((
                format!("{g}:{n}"),
                t.shape().to_vec(),
                t.data().iter().map(|x| x.to_bits()).collect(),
            ));
        }
    }
    v
}

/// metrics.json's epochs without the wall-clock fields.
fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap()).unwrap();
    j["epochs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let mut e = e.clone();
            let o = e.as_object_mut().unwrap();
            o.remove("epoch_seconds");
            o.remove("train_img_per_s");
            e
        })
        .collect()
}

/// The unbroken two-epoch run that every interrupted one is compared with, trained once per
/// binary (by whichever test asks first; the others wait for it).
fn unbroken() -> &'static PathBuf {
    static R: OnceLock<PathBuf> = OnceLock::new();
    R.get_or_init(|| {
        let d = tmp("unbroken");
        assert_ok(&train(scene(), &d, &[]));
        d
    })
}

/// `dir` ended its two epochs with exactly the unbroken run's weights, loss parameters, Adam
/// state and metrics, at an epoch's end.
fn assert_same_as_unbroken(dir: &Path, what: &str) {
    let a = Checkpoint::load(&unbroken().join("checkpoint.safetensors")).unwrap();
    let b = Checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
    assert_eq!((a.epoch, a.adam_step), (b.epoch, b.adam_step), "{what}");
    let (sa, sb) = (state(&a), state(&b));
    assert_eq!(sa.len(), sb.len(), "{what}");
    for (x, y) in sa.iter().zip(&sb) {
        assert!(x == y, "{what}: {} differs from the unbroken run", x.0);
    }
    assert_eq!(metrics(unbroken()), metrics(dir), "{what}: metrics differ");
    assert!(
        !b.extra.contains_key("epoch_progress"),
        "{what}: the final checkpoint is mid-epoch"
    );
}

/// The names in `dir`, sorted.
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    v.sort();
    v
}

/// The temporary files of atomic writes left in `dir`.
fn temporaries(dir: &Path) -> Vec<String> {
    names(dir)
        .into_iter()
        .filter(|n| n.starts_with('.') && n.ends_with(".tmp"))
        .collect()
}

/// After a kill: the checkpoint, if any, loads; no other safetensors file is there.
fn assert_folder_loads(dir: &Path, what: &str) {
    let ck = dir.join("checkpoint.safetensors");
    if ck.exists() {
        if let Err(e) = Checkpoint::load(&ck) {
            panic!("after {what}: the run folder's checkpoint does not load: {e:#}");
        }
    }
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let n = e.file_name().to_string_lossy().to_string();
        assert!(
            n == "checkpoint.safetensors" || !n.ends_with(".safetensors"),
            "after {what}: unexpected {n}"
        );
    }
    if dir.join("metrics.json").exists() {
        let _: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("metrics.json")).unwrap())
                .unwrap_or_else(|e| panic!("after {what}: metrics.json is not JSON: {e}"));
    }
}

#[test]
fn second_run_on_the_same_folder_is_refused() {
    let dir = tmp("locked");
    let mut first = spawn_train(scene(), &dir, &[]);
    let mut lines = BufReader::new(first.stderr.take().unwrap()).lines();
    // Wait until the first run is training (it holds the lock from its start).
    for l in lines.by_ref() {
        if l.unwrap().starts_with("trace: step") {
            break;
        }
    }
    let o = train(scene(), &dir, &["--resume"]);
    let want = format!(
        "{}: the run folder is in use by another training run (pid {} ",
        dir.display(),
        first.id()
    );
    assert_fails_with(&o, &want);
    first.kill().unwrap();
    first.wait().unwrap();
    // The dead run's lock file is still there but holds no OS lock: a resume proceeds.
    assert!(dir.join(".lock").exists());
    assert_ok(&train(scene(), &dir, &["--resume", "--epochs", "1"]));
}

/// A copy of the scene whose training frame seq-01/frame-000005 has an absurd (finite)
/// translation, so the loss of any batch holding it overflows to infinity.
fn poisoned_scene() -> PathBuf {
    let d = tmp("poisoned");
    for e in walk(scene()) {
        let rel = e.strip_prefix(scene()).unwrap();
        let to = d.join(rel);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(&e, &to).unwrap();
    }
    std::fs::write(
        d.join("seq-01/frame-000005.pose.txt"),
        "1 0 0 1e300\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
    )
    .unwrap();
    d
}

fn walk(d: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    for e in std::fs::read_dir(d).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            v.extend(walk(&p));
        } else {
            v.push(p);
        }
    }
    v
}

#[test]
fn nonfinite_loss_stops_or_is_skipped_and_counted() {
    let data = poisoned_scene();
    let dir = tmp("nan-stop");
    let o = train(&data, &dir, &["--epochs", "1"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    let msg = err
        .lines()
        .find(|l| l.starts_with("error: "))
        .unwrap_or_default();
    assert!(msg.contains("error: epoch 1, step "), "{msg}");
    assert!(msg.contains("of 6: the loss"), "{msg}");
    assert!(msg.contains("is not finite"), "{msg}");
    assert!(msg.contains("seq-01/frame-000005.color.png"), "{msg}");
    assert!(msg.contains("--skip-nonfinite"), "{msg}");
    // Whatever was saved before the stop loads and holds only finite numbers.
    if dir.join("checkpoint.safetensors").exists() {
        let c = Checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
        for (n, _, bits) in state(&c) {
            assert!(bits.iter().all(|&b| f32::from_bits(b).is_finite()), "{n}");
        }
    }

    let dir = tmp("nan-skip");
    let o = train(&data, &dir, &["--skip-nonfinite"]);
    assert_ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.matches("batch skipped").count(), 2, "{err}");
    let m = metrics(&dir);
    assert_eq!(m.len(), 2);
    for e in &m {
        assert_eq!(e["skipped_batches"], 1, "{e}");
        assert!(e["train_loss"].as_f64().unwrap().is_finite(), "{e}");
    }
    let c = Checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
    assert_eq!(c.adam_step, 10, "2 epochs × (6 − 1 skipped) steps");
    for (n, _, bits) in state(&c) {
        assert!(bits.iter().all(|&b| f32::from_bits(b).is_finite()), "{n}");
    }
}

#[test]
fn the_metrics_history_in_a_checkpoint_parses_back_bit_for_bit() {
    // A resumed run writes metrics.json again from the history its checkpoint holds as JSON;
    // this throughput, seen in a run, came back 1 ulp off (…29805) without serde_json's
    // float_roundtrip, so the rewritten file differed from the one it replaced.
    let s = "63.772237030298044";
    let x: f64 = serde_json::from_str(s).unwrap();
    assert_eq!(serde_json::to_string(&x).unwrap(), s);
}
