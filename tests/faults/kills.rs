//! SIGKILL at planned moments, then `--resume`.
//!
//! Each kill has a window in the run: it lands a planned delay after the trace event `trigger`,
//! or at the event `bound` if the run gets there first, where it holds
//! (`LIEPOSENET_TRACE_HOLD=bound`, armed by `LIEPOSENET_TRACE_HOLD_AFTER=trigger`). A run cannot
//! end before its kill, and the windows follow each other in the run's order, so whichever
//! checkpoint a kill leaves, the next resumed run passes the next trigger: every planned kill
//! lands. The plan comes from seed 1 (`LIEPOSENET_KILL_SEED` picks another) and is printed.

use super::*;
use rand::{Rng, SeedableRng};
use std::os::unix::process::ExitStatusExt;
use std::time::Duration;

/// One planned kill.
struct Kill {
    trigger: String,
    /// Where the run holds if the delay has not ended yet (the first event starting with it
    /// from `trigger` on).
    bound: String,
    delay_ms: u64,
}

impl Kill {
    fn new(trigger: String, bound: &str, delay_ms: u64) -> Kill {
        Kill {
            trigger,
            bound: bound.to_string(),
            delay_ms,
        }
    }
}

impl std::fmt::Display for Kill {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "{} ms after `{}`, at `{}` at the latest",
            self.delay_ms, self.trigger, self.bound
        )
    }
}

/// Three kills an epoch, in the run's order: inside a step (which may hold a checkpoint write),
/// inside the write of the checkpoint after step 4, and inside the evaluation or the
/// end-of-epoch writes (checkpoint, metrics.json, metrics.csv).
fn plan(seed: u64) -> Vec<Kill> {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut v = Vec::new();
    for e in 1..=2 {
        let k = rng.gen_range(1..=3);
        v.push(Kill::new(
            format!("step {e} {k}"),
            &format!("step {e} {}", k + 1),
            rng.gen_range(0..150),
        ));
        v.push(Kill::new(
            format!("checkpoint begin {e} 4"),
            "atomic write staged checkpoint.safetensors",
            rng.gen_range(0..200),
        ));
        v.push(if rng.gen_bool(0.5) {
            Kill::new(
                format!("eval begin {e}"),
                &format!("eval end {e}"),
                rng.gen_range(0..100),
            )
        } else {
            Kill::new(
                format!("checkpoint begin {e} end"),
                "atomic write staged metrics.csv",
                rng.gen_range(0..200),
            )
        });
    }
    v
}

/// Runs a resumed training into `dir` and SIGKILLs it as `k` plans; panics unless the kill
/// landed in its window. Returns whether the run was holding at the bound when killed.
fn run_and_kill(dir: &Path, k: &Kill) -> bool {
    let mut child = bin()
        .args(train_args(scene(), dir, &["--resume"]))
        .env("LIEPOSENET_TRACE_HOLD", &k.bound)
        .env("LIEPOSENET_TRACE_HOLD_AFTER", &k.trigger)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = Vec::new();
    let mut reached = false;
    for line in lines.by_ref().map_while(Result::ok) {
        reached = line.strip_prefix("trace: ") == Some(k.trigger.as_str());
        let early = line == "trace: holding";
        seen.push(line);
        if early {
            let _ = child.kill();
            panic!(
                "kill {k}: the run held before its trigger:\n{}",
                seen.join("\n")
            );
        }
        if reached {
            break;
        }
    }
    if !reached {
        let status = child.wait().unwrap();
        panic!(
            "kill {k}: the run ended ({status}) without reaching its trigger:\n{}",
            seen.join("\n")
        );
    }
    // Keep draining so the child never blocks on a full pipe; say when it holds.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for l in lines.map_while(Result::ok) {
            if l == "trace: holding" {
                let _ = tx.send(());
            }
        }
    });
    let held = rx.recv_timeout(Duration::from_millis(k.delay_ms)).is_ok();
    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    assert_eq!(
        status.signal(),
        Some(9),
        "kill {k}: the run ended on its own ({status}) before the kill"
    );
    held
}

#[test]
fn killed_and_resumed_run_equals_an_unbroken_one() {
    let seed: u64 = std::env::var("LIEPOSENET_KILL_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        // A fixed plan by default, so a failure replays; the variable tries others.
        .unwrap_or(1);
    let plan = plan(seed);
    eprintln!("kill plan of seed {seed} (LIEPOSENET_KILL_SEED={seed} replays it):");
    for (i, k) in plan.iter().enumerate() {
        eprintln!("  kill {} of {}: {k}", i + 1, plan.len());
    }
    // The unbroken run, on the other core meanwhile.
    let reference = std::thread::spawn(|| unbroken().clone());
    let dir = tmp("killed");
    for (i, k) in plan.iter().enumerate() {
        let held = run_and_kill(&dir, k);
        let what = format!("kill {} of {} ({k})", i + 1, plan.len());
        eprintln!(
            "{what}: landed {}",
            if held {
                "holding at the bound"
            } else {
                "after the delay"
            }
        );
        assert_folder_loads(&dir, &what);
    }
    // Finish after the last kill.
    assert_ok(&train(scene(), &dir, &["--resume"]));
    reference.join().unwrap();
    assert_same_as_unbroken(&dir, &format!("after {} kills", plan.len()));
    // The stale temporaries of killed writers were cleared by the next run.
    let left = temporaries(&dir);
    assert!(left.is_empty(), "temporary files left: {left:?}");
}

/// Runs a resumed training until the event `trigger`, and SIGKILLs it at the event `bound`
/// after it, where it holds.
pub(super) fn kill_at(dir: &Path, trigger: &str, bound: &str) {
    let k = Kill::new(trigger.into(), bound, 60_000);
    assert!(run_and_kill(dir, &k), "kill {k}: not held at the bound");
}

/// Trains `dir` through epoch 1 (its checkpoint and metrics written) and kills the run as
/// epoch 2 starts, so a resume's files are those of this two-epoch run.
pub(super) fn epoch_1_done(dir: &Path) {
    kill_at(dir, "checkpoint end 1 end", "step 2 1");
}

#[test]
fn a_kill_inside_a_checkpoint_write_keeps_the_previous_checkpoint() {
    let scene = scene();
    let dir = tmp("held");
    // A first checkpoint to protect: the run is killed just after writing it.
    kill_at(&dir, "checkpoint end 1 2", "step 1 3");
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
    let staged: Vec<String> = temporaries(&dir)
        .into_iter()
        .filter(|n| n.starts_with(".checkpoint.safetensors."))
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
    // Killed right after the first mid-epoch checkpoint (after step 2 of epoch 1) is complete.
    kill_at(&dir, "checkpoint end 1 2", "step 1 3");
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
