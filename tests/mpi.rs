//! Data-parallel training under `mpirun` (built with `--features mpi`; `.ci/run` runs these):
//! with sync batch-norm 2 ranks match one process with the whole batch; without it the ranks
//! stay bit-identical; a rank killed mid-run ends the job with an error naming it, and the run
//! resumed from its checkpoint matches an unbroken one; a stuck rank ends the job by timeout.
//!
//! The ranks are this test executable itself, started by `mpirun` on the ignored test
//! `rank_child` (which dumps each rank's final weights), or the `lieposenet` binary.
#![cfg(feature = "mpi")]

mod common;

use common::scratch;

use lieposenet::io::Checkpoint;
use lieposenet::run::{TrainConfig, Trainer};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn tmp(name: &str) -> PathBuf {
    scratch::dir("mpi", name)
}

/// 64×48 images, 2×12 train frames (3 global batches of 8), 12 test frames.
fn scene() -> &'static PathBuf {
    static S: OnceLock<PathBuf> = OnceLock::new();
    S.get_or_init(|| scratch::tiny_scene(tmp("scene"), 12))
}

fn config(data: &Path, out: PathBuf, epochs: usize, sync_bn: bool) -> TrainConfig {
    TrainConfig {
        data: data.to_path_buf(),
        loss: lieposenet::loss::LossKind::LieFull,
        arch: lieposenet::model::Arch::ResNet18,
        hidden: 64,
        epochs,
        batch: 8,
        lr: 1e-3,
        size: 32,
        seed: 11,
        out,
        sync_bn,
        ..TrainConfig::default()
    }
}

/// Every tensor of the model (weights and running statistics) and the loss parameters.
fn weights(t: &Trainer) -> Vec<(String, Vec<f32>)> {
    let mut w: Vec<(String, Vec<f32>)> = t
        .net
        .state_dict()
        .into_iter()
        .map(|(n, v)| (n, v.into_data()))
        .collect();
    w.extend(
        t.loss
            .params()
            .iter()
            .map(|p| (p.name.clone(), p.value.clone())),
    );
    w
}

fn mpirun(n: usize) -> Command {
    let mut c = Command::new("mpirun");
    c.args([
        "--oversubscribe",
        "--allow-run-as-root",
        "-n",
        &n.to_string(),
    ])
    .env("RAYON_NUM_THREADS", "1")
    .env("OMPI_MCA_rmaps_base_oversubscribe", "1");
    c
}

fn check(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed: {}\n{}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// One rank of a run started by [`run_ranks`]: trains, then writes its weights as JSON to
/// `OUT/rank-R.bin`. Ignored unless started that way.
#[test]
#[ignore]
fn rank_child() {
    let Ok(out) = std::env::var("LIEPOSENET_TEST_OUT") else {
        return;
    };
    let data = PathBuf::from(std::env::var("LIEPOSENET_TEST_DATA").unwrap());
    let sync_bn = std::env::var("LIEPOSENET_TEST_SYNC_BN").as_deref() == Ok("1");
    let epochs: usize = std::env::var("LIEPOSENET_TEST_EPOCHS")
        .unwrap()
        .parse()
        .unwrap();
    let comm = lieposenet::run::dist::init(60.0).unwrap();
    assert_eq!(comm.size(), 2, "started without mpirun -n 2");
    let out = PathBuf::from(out);
    let mut t =
        Trainer::with_comm(config(&data, out.clone(), epochs, sync_bn), false, comm).unwrap();
    t.run(false, |_| {}).unwrap();
    let file = out.join(format!("rank-{}.bin", t.comm.rank()));
    std::fs::write(&file, encode(&weights(&t))).unwrap_or_else(|e| panic!("{file:?}: {e}"));
    t.comm.close();
}

/// Weight lists as bytes: per tensor the name's length (u32), the name, the element count
/// (u64) and the f32 values, little-endian (a third of the JSON it replaces: 45 vs 136 MB).
fn encode(w: &[(String, Vec<f32>)]) -> Vec<u8> {
    let mut b = Vec::new();
    for (n, v) in w {
        b.extend_from_slice(&(n.len() as u32).to_le_bytes());
        b.extend_from_slice(n.as_bytes());
        b.extend_from_slice(&(v.len() as u64).to_le_bytes());
        for x in v {
            b.extend_from_slice(&x.to_le_bytes());
        }
    }
    b
}

fn decode(mut b: &[u8]) -> Vec<(String, Vec<f32>)> {
    fn take<'a>(b: &mut &'a [u8], n: usize) -> &'a [u8] {
        assert!(b.len() >= n, "rank dump truncated");
        let (h, t) = b.split_at(n);
        *b = t;
        h
    }
    let mut w = Vec::new();
    while !b.is_empty() {
        let len = u32::from_le_bytes(take(&mut b, 4).try_into().unwrap()) as usize;
        let name = String::from_utf8(take(&mut b, len).to_vec()).unwrap();
        let count = u64::from_le_bytes(take(&mut b, 8).try_into().unwrap()) as usize;
        let v = take(&mut b, 4 * count)
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        w.push((name, v));
    }
    w
}

/// Runs [`rank_child`] on 2 ranks; returns each rank's weights.
fn run_ranks(
    out: &Path,
    epochs: usize,
    sync_bn: bool,
    data: &Path,
) -> Vec<Vec<(String, Vec<f32>)>> {
    let exe = std::env::current_exe().unwrap();
    let o = mpirun(2)
        .arg(&exe)
        .args(["--exact", "rank_child", "--ignored", "--test-threads=1"])
        .env("LIEPOSENET_TEST_OUT", out)
        .env("LIEPOSENET_TEST_DATA", data)
        .env("LIEPOSENET_TEST_SYNC_BN", if sync_bn { "1" } else { "0" })
        .env("LIEPOSENET_TEST_EPOCHS", epochs.to_string())
        .output()
        .expect("run mpirun (is OpenMPI installed?)");
    check(&o, "mpirun -n 2 rank_child");
    (0..2)
        .map(|r| {
            let f = out.join(format!("rank-{r}.bin"));
            decode(&std::fs::read(&f).unwrap_or_else(|e| panic!("{f:?}: {e}")))
        })
        .collect()
}

#[test]
fn without_sync_bn_the_ranks_stay_bit_identical() {
    let out = tmp("plain");
    let w = run_ranks(&out, 2, false, scene());
    assert_eq!(w[0].len(), w[1].len());
    for ((n0, a), (n1, b)) in w[0].iter().zip(&w[1]) {
        assert_eq!(n0, n1);
        assert!(
            a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "{n0} differs between rank 0 and rank 1"
        );
    }
    // The weights moved (the test would pass trivially on untrained weights).
    let fresh = Trainer::new(config(scene(), tmp("plain-fresh"), 0, false), false).unwrap();
    let moved = weights(&fresh)
        .iter()
        .zip(&w[0])
        .filter(|((_, a), (_, b))| a != b)
        .count();
    assert!(moved > w[0].len() / 2, "only {moved} tensors changed");
}

/// Relative differences `|a−b|/(1+|a|)` between two weight lists: (worst and its tensor, mean,
/// share of elements above 1e-5).
fn differences(a: &[(String, Vec<f32>)], b: &[(String, Vec<f32>)]) -> (f64, String, f64, f64) {
    let (mut worst, mut at, mut sum, mut big, mut count) = (0.0f64, String::new(), 0.0, 0, 0);
    for ((name, x), (n2, y)) in a.iter().zip(b) {
        assert_eq!(name, n2);
        for (&x, &y) in x.iter().zip(y) {
            let e = (x as f64 - y as f64).abs() / (1.0 + x.abs() as f64);
            if e > worst {
                worst = e;
                at = name.clone();
            }
            sum += e;
            big += (e > 1e-5) as usize;
            count += 1;
        }
    }
    (worst, at, sum / count as f64, big as f64 / count as f64)
}

/// A scene of exactly one global batch (2×4 train frames).
fn one_batch_scene() -> &'static PathBuf {
    static S: OnceLock<PathBuf> = OnceLock::new();
    S.get_or_init(|| scratch::tiny_scene(tmp("scene-1batch"), 4))
}

fn one_process(data: &Path, name: &str) -> Vec<(String, Vec<f32>)> {
    let mut one = Trainer::new(config(data, tmp(name), 1, false), false).unwrap();
    one.run(false, |_| {}).unwrap();
    weights(&one)
}

#[test]
fn with_sync_bn_two_ranks_match_one_process_with_the_whole_batch() {
    // One step: the same arithmetic up to the order of sums (batch-norm sums per rank, then
    // across ranks; weight gradients over 4+4 samples instead of 8), so f32 rounding (~1e-7
    // relative). Adam's first step is lr·g/(|g|+ε), ±lr whatever |g|: where a gradient is ~0,
    // rounding can flip its sign and move a weight by 2·lr (2e-3) the other way; only a few
    // weights (measured: 2 in a million) may do that.
    let one_sync = run_ranks(&tmp("sync1"), 1, true, one_batch_scene());
    let one_ref = one_process(one_batch_scene(), "sync1-one");
    let (w1, at1, mean1, big1) = differences(&one_ref, &one_sync[0]);
    eprintln!(
        "1 step, sync batch-norm vs 1 process: worst {w1:.2e} ({at1}), mean {mean1:.2e}, \
         {:.5}% above 1e-5",
        100.0 * big1
    );
    assert!(one_sync[0] == one_sync[1], "sync batch-norm ranks differ");
    assert!(mean1 < 1e-8, "1 step: mean relative difference {mean1:e}");
    assert!(
        big1 < 1e-5,
        "1 step: {:.5}% of weights differ by > 1e-5",
        100.0 * big1
    );
    assert!(
        w1 < 2.5e-3,
        "1 step: worst difference {w1:e} beyond a sign flip"
    );

    // Three steps: the few flipped weights change the next gradients, and Adam's normalised
    // steps spread that; the typical difference must stay small (mean < 5e-5) and far (≥ 50×)
    // below that of per-rank batch-norm statistics, the computation sync batch-norm replaces.
    // How small depends on the kernels' per-op rounding, which decides how many signs flip:
    // measured mean 3.9e-6 with direct convolutions only, 1.3e-5 with Winograd F(4×4,3×3) on
    // the 3×3 layers (per-rank statistics: 1.2e-3).
    let sync = run_ranks(&tmp("sync3"), 1, true, scene());
    let plain = run_ranks(&tmp("plain3"), 1, false, scene());
    let reference = one_process(scene(), "sync3-one");
    let (sw, sat, smean, sbig) = differences(&reference, &sync[0]);
    let (pw, pat, pmean, pbig) = differences(&reference, &plain[0]);
    eprintln!(
        "3 steps vs 1 process: sync batch-norm worst {sw:.2e} ({sat}), mean {smean:.2e}, \
         {:.3}% above 1e-5; per-rank batch-norm worst {pw:.2e} ({pat}), mean {pmean:.2e}, \
         {:.3}% above 1e-5",
        100.0 * sbig,
        100.0 * pbig
    );
    assert!(sync[0] == sync[1], "sync batch-norm ranks differ");
    assert!(smean < 5e-5, "3 steps: mean relative difference {smean:e}");
    assert!(
        pmean > 50.0 * smean,
        "per-rank batch-norm ({pmean:e}) is about as close to one process as sync ({smean:e})"
    );
}

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_lieposenet")
}

fn train_args(out: &Path, epochs: usize) -> Vec<String> {
    let data = scene().display().to_string();
    let (epochs, out) = (epochs.to_string(), out.display().to_string());
    [
        "train", "--data", &data, "--loss", "lie-full", "--arch", "resnet18", "--hidden", "64",
        "--size", "32", "--batch", "8", "--lr", "1e-3", "--seed", "5", "--quiet", "--epochs",
        &epochs, "--out", &out,
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

/// The ranks (pid, rank) started by the mpirun with process id `pid`.
fn ranks_of(pid: u32) -> Vec<(u32, usize)> {
    let mut out = Vec::new();
    let children =
        std::fs::read_to_string(format!("/proc/{pid}/task/{pid}/children")).unwrap_or_default();
    for c in children.split_whitespace() {
        let env = std::fs::read(format!("/proc/{c}/environ")).unwrap_or_default();
        for kv in env.split(|&b| b == 0) {
            if let Some(r) = kv.strip_prefix(b"OMPI_COMM_WORLD_RANK=") {
                let r: usize = String::from_utf8_lossy(r).parse().unwrap();
                out.push((c.parse().unwrap(), r));
            }
        }
    }
    out
}

/// The process id of rank `rank` of the job that mpirun `job` started.
fn rank_pid(job: &Child, rank: usize) -> u32 {
    let ranks = ranks_of(job.id());
    let &(pid, _) = ranks
        .iter()
        .find(|(_, r)| *r == rank)
        .unwrap_or_else(|| panic!("rank {rank} not found among mpirun's children: {ranks:?}"));
    pid
}

/// Sends `sig` (`-KILL`, `-STOP`) to process `pid`.
fn signal(pid: u32, sig: &str) {
    Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap();
}

/// Starts the binary on two ranks with `args`, its output captured for `wait_with_output`.
fn spawn_two_ranks(args: &[String]) -> Child {
    mpirun(2)
        .arg(bin())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits until `f()` holds, failing if `job` ends first or `limit` passes.
fn wait_for(job: &mut Child, what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        if let Some(st) = job.try_wait().unwrap() {
            let mut err = String::new();
            if let Some(e) = job.stderr.as_mut() {
                let _ = e.read_to_string(&mut err);
            }
            panic!("the job ended ({st}) before {what}: {err}");
        }
        if t.elapsed() > limit {
            let _ = job.kill();
            panic!("timed out waiting for {what}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn epoch_of(ckpt: &Path) -> usize {
    Checkpoint::load(ckpt).map(|c| c.epoch).unwrap_or(0)
}

#[test]
fn a_killed_rank_ends_the_job_and_the_resumed_run_matches_an_unbroken_one() {
    // Unbroken: 3 epochs on 2 ranks.
    let a = tmp("unbroken");
    let o = mpirun(2)
        .arg(bin())
        .args(train_args(&a, 3))
        .output()
        .unwrap();
    check(&o, "unbroken run");
    // Broken: rank 1 is killed (SIGKILL) once epoch 1's checkpoint exists.
    let b = tmp("broken");
    let mut job = spawn_two_ranks(&train_args(&b, 3));
    let ckpt = b.join("checkpoint.safetensors");
    wait_for(
        &mut job,
        "epoch 1's checkpoint",
        Duration::from_secs(120),
        || ckpt.exists() && epoch_of(&ckpt) >= 1,
    );
    let victim = rank_pid(&job, 1);
    let t = Instant::now();
    signal(victim, "-KILL");
    let o = job.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    eprintln!(
        "killed rank 1; the job ended in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    assert!(!o.status.success(), "the job survived a dead rank");
    assert!(
        t.elapsed() < Duration::from_secs(60),
        "the job took {:?} to end",
        t.elapsed()
    );
    assert!(
        err.contains("rank 1"),
        "the error does not name rank 1: {err}"
    );
    let done = epoch_of(&ckpt);
    assert!((1..3).contains(&done), "checkpoint at epoch {done}");
    // Resume to 3 epochs: bit-identical to the unbroken run.
    let mut args = train_args(&b, 3);
    args.push("--resume".into());
    let o = mpirun(2).arg(bin()).args(&args).output().unwrap();
    check(&o, "resumed run");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        !out.contains("epoch  1 "),
        "resume retrained epoch 1: {out}"
    );
    let ca = Checkpoint::load(&a.join("checkpoint.safetensors")).unwrap();
    let cb = Checkpoint::load(&ckpt).unwrap();
    assert_eq!(cb.epoch, 3);
    assert!(
        ca.model == cb.model,
        "resumed weights differ from the unbroken run's"
    );
    assert!(ca.loss_params == cb.loss_params && ca.adam_m == cb.adam_m);
}

#[test]
fn a_stuck_rank_ends_the_job_by_timeout_with_an_error() {
    let d = tmp("stuck");
    let mut args = train_args(&d, 50);
    args.extend(["--comm-timeout".into(), "10".into()]);
    let mut job = spawn_two_ranks(&args);
    let ckpt = d.join("checkpoint.safetensors");
    wait_for(
        &mut job,
        "epoch 1's checkpoint",
        Duration::from_secs(120),
        || ckpt.exists(),
    );
    let victim = rank_pid(&job, 1);
    signal(victim, "-STOP");
    let t = Instant::now();
    let o = job.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    eprintln!(
        "stopped rank 1; the job ended in {:.1} s",
        t.elapsed().as_secs_f64()
    );
    assert!(!o.status.success());
    assert!(t.elapsed() < Duration::from_secs(60), "{:?}", t.elapsed());
    assert!(
        err.contains("rank 0 of 2") && err.contains("did not complete within 10 s"),
        "{err}"
    );
}
