//! Training under faults, through the command line on a tiny scene (48×36 frames, 24 train and
//! 12 test, ResNet18 with a 16-wide head at 32 px, batch 4: 6 steps an epoch):
//! - SIGKILL at random moments (inside a step, inside a checkpoint write, inside evaluation),
//!   several times, then `--resume`: the same weights, optimiser state and metrics as an unbroken
//!   run, and after every kill the folder's checkpoint loads;
//! - a second run on the same `--out` is refused while the first holds it;
//! - a non-finite loss stops the run naming epoch, step and frames; `--skip-nonfinite` skips
//!   and counts it.
//!
//! The kill moments come from a seeded plan (seed 1; `LIEPOSENET_KILL_SEED` picks another and
//! the seed is printed); one kill is held inside a checkpoint write by a trace point.

mod common;

use common::scratch;

use lieposenet::io::Checkpoint;
use rand::{Rng, SeedableRng};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::Duration;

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
        "--checkpoint-every",
        "2",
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
    if !extra.contains(&"--epochs") {
        a.extend(["--epochs".to_string(), "2".to_string()]);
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

/// Runs a resumed training until its `nth` trace line starting with `event`, waits `delay_ms`,
/// and SIGKILLs it. Returns false if the run ended on its own first.
fn run_and_kill(dir: &Path, event: &str, nth: usize, delay_ms: u64) -> bool {
    let mut child = spawn_train(scene(), dir, &["--resume"]);
    let stderr = child.stderr.take().unwrap();
    let mut seen = 0;
    let mut lines = BufReader::new(stderr).lines();
    let mut hit = false;
    for line in lines.by_ref() {
        let line = line.unwrap();
        if line
            .strip_prefix("trace: ")
            .is_some_and(|l| l.starts_with(event))
        {
            seen += 1;
            if seen == nth {
                hit = true;
                break;
            }
        }
    }
    if hit {
        std::thread::sleep(Duration::from_millis(delay_ms));
        child.kill().unwrap(); // SIGKILL
                               // Keep draining so the child never blocks on a full pipe before the signal lands.
        std::thread::spawn(move || for _ in lines {});
    }
    let status = child.wait().unwrap();
    if !hit {
        assert!(status.success(), "run failed before the planned kill");
    }
    hit
}

#[test]
fn killed_and_resumed_run_equals_an_unbroken_one() {
    let seed: u64 = std::env::var("LIEPOSENET_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        // A fixed plan by default, so a failure replays; the variable tries others.
        .unwrap_or(1);
    eprintln!("kill plan seed {seed} (LIEPOSENET_KILL_SEED={seed} replays it)");
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let scene = scene();
    // The unbroken run, on the other core meanwhile.
    let ref_dir = tmp("unbroken");
    let reference = bin()
        .args(train_args(scene, &ref_dir, &[]))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let dir = tmp("killed");
    // Each kill lands after the nth trace event of that process plus a random delay. A
    // checkpoint write takes some hundreds of ms here, a step and an evaluation ~0.1–0.3 s.
    let plan: [(&str, usize, u64); 6] = [
        ("step", rng.gen_range(2..=4), rng.gen_range(0..150)),
        ("checkpoint begin", 1, rng.gen_range(0..200)),
        ("eval begin", 1, rng.gen_range(0..100)),
        ("step", rng.gen_range(1..=3), rng.gen_range(0..150)),
        (
            "checkpoint begin",
            rng.gen_range(1..=2),
            rng.gen_range(0..200),
        ),
        ("eval begin", 1, rng.gen_range(0..100)),
    ];
    let mut kills = 0;
    for (event, nth, delay) in plan {
        let what = format!("a kill {delay} ms after `{event}` #{nth}");
        let killed = run_and_kill(&dir, event, nth, delay);
        eprintln!(
            "{what}: {}",
            if killed { "killed" } else { "ran to the end" }
        );
        kills += killed as usize;
        assert_folder_loads(&dir, &what);
    }
    // Finish (a no-op if the last plan entry already let the run end).
    assert_ok(&train(scene, &dir, &["--resume"]));
    assert!(kills >= 3, "only {kills} of the planned kills happened");
    let reference = reference.wait_with_output().unwrap();
    assert_ok(&reference);
    let a = Checkpoint::load(&ref_dir.join("checkpoint.safetensors")).unwrap();
    let b = Checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
    assert_eq!((a.epoch, a.adam_step), (b.epoch, b.adam_step));
    let (sa, sb) = (state(&a), state(&b));
    assert_eq!(sa.len(), sb.len());
    for (x, y) in sa.iter().zip(&sb) {
        assert!(
            x == y,
            "after {kills} kills, {} differs from the unbroken run",
            x.0
        );
    }
    assert_eq!(metrics(&ref_dir), metrics(&dir), "metrics differ");
    assert!(
        !b.extra.contains_key("epoch_progress"),
        "final checkpoint is mid-epoch"
    );
    // The stale temporaries of killed writers were cleared by the next run.
    let left: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
}

#[test]
fn a_kill_inside_a_checkpoint_write_keeps_the_previous_checkpoint() {
    let scene = scene();
    let dir = tmp("held");
    // A first checkpoint to protect: the run is killed just after writing it.
    assert!(
        run_and_kill(&dir, "checkpoint end", 1, 0),
        "the first run ended before a checkpoint"
    );
    let ck = dir.join("checkpoint.safetensors");
    let before = std::fs::read(&ck).unwrap();
    // The resumed run stops inside its next checkpoint write, after the new bytes are staged in
    // the temporary file and before the rename, and is killed there: the kill lands inside the
    // write every time, not only when a random delay happens to.
    let mut child = bin()
        .args(train_args(scene, &dir, &["--resume"]))
        .env(
            "LIEPOSENET_TRACE_HOLD",
            "atomic write staged checkpoint.safetensors",
        )
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let held = lines
        .by_ref()
        .map_while(Result::ok)
        .any(|l| l == "trace: holding");
    let staged: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(".checkpoint.safetensors.") && n.ends_with(".tmp"))
        .collect();
    child.kill().unwrap();
    std::thread::spawn(move || for _ in lines {});
    child.wait().unwrap();
    assert!(held, "the resumed run never reached its checkpoint write");
    assert_eq!(
        staged.len(),
        1,
        "no staged temporary file at the kill: {staged:?}"
    );
    assert!(
        std::fs::read(&ck).unwrap() == before,
        "the kill inside the write changed the previous checkpoint"
    );
    assert_folder_loads(&dir, "a kill inside a checkpoint write");
    // The next run resumes from the kept checkpoint, ends, and clears the killed writer's file.
    assert_ok(&train(scene, &dir, &["--resume"]));
    assert!(
        !dir.join(&staged[0]).exists(),
        "{} was left behind",
        staged[0]
    );
    let end = Checkpoint::load(&ck).unwrap();
    assert_eq!(end.epoch, 2, "the resumed run did not finish its epochs");
}

#[test]
fn mid_epoch_checkpoint_resumes_at_its_step() {
    let dir = tmp("mid");
    // Kill right after the first mid-epoch checkpoint (after step 2 of epoch 1) is complete.
    assert!(run_and_kill(&dir, "checkpoint end", 1, 0));
    let c = Checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
    assert_eq!(c.epoch, 0);
    assert_eq!(c.adam_step, 2);
    let p: serde_json::Value = serde_json::from_str(&c.extra["epoch_progress"]).unwrap();
    assert_eq!(p["step"], 2);
    assert_eq!(p["images"], 8);
    let o = train(scene(), &dir, &["--resume", "--epochs", "1"]);
    assert_ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("resuming epoch 1 at step 3"), "{err}");
    let steps: Vec<&str> = err
        .lines()
        .filter(|l| l.starts_with("trace: step"))
        .collect();
    assert_eq!(
        steps,
        [
            "trace: step 1 3",
            "trace: step 1 4",
            "trace: step 1 5",
            "trace: step 1 6"
        ]
    );

    // A loss parameter of the wrong length is an error on resume, not skipped.
    let mut c = Checkpoint::load(&dir.join("checkpoint.safetensors")).unwrap();
    let name = c.loss_params[0].0.clone();
    let n = c.loss_params[0].1.len();
    let longer = || lieposenet::Tensor::from_vec(&[n + 1], vec![0.5; n + 1]);
    c.loss_params[0].1 = longer();
    for list in [&mut c.adam_m, &mut c.adam_v] {
        for (m, v) in list.iter_mut() {
            if *m == name {
                *v = longer();
            }
        }
    }
    let bad = tmp("bad-loss-param");
    c.save(&bad.join("checkpoint.safetensors")).unwrap();
    let o = train(scene(), &bad, &["--resume"]);
    assert_fails_with(
        &o,
        &format!(
            "cannot resume: checkpoint: loss parameter {name} has {} values, the loss lie-full needs {n}",
            n + 1
        ),
    );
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
