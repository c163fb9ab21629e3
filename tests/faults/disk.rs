//! The disk under the run folder failing: full (a small tmpfs, mounted here as root), a file
//! size limit (`RLIMIT_FSIZE`, through bash's `ulimit -f`), and each step of an atomic write
//! failing (`LIEPOSENET_FAULT`). Each time the run stops with an error naming the file, the
//! step and the cause, leaves the previous checkpoint and metrics byte-identical and no
//! temporary file, and a `--resume` once the disk is fine again ends exactly like an unbroken
//! run.

use super::*;
use crate::kills;
use std::io::Write;

/// The run folder's files an interrupted write must leave as they were.
const KEPT: [&str; 3] = ["checkpoint.safetensors", "metrics.json", "metrics.csv"];

fn snapshot(dir: &Path) -> Vec<Vec<u8>> {
    KEPT.iter()
        .map(|f| std::fs::read(dir.join(f)).unwrap())
        .collect()
}

/// After a failed write: the files are as in `before`, the checkpoint loads and holds `epoch`
/// epochs, and nothing else is in the folder.
fn assert_intact(dir: &Path, before: &[Vec<u8>], epoch: usize, what: &str) {
    for (f, b) in KEPT.iter().zip(before) {
        assert!(
            std::fs::read(dir.join(f)).unwrap() == *b,
            "{what}: {f} changed"
        );
    }
    let c = Checkpoint::load(&dir.join("checkpoint.safetensors"))
        .unwrap_or_else(|e| panic!("{what}: the checkpoint does not load: {e:#}"));
    assert_eq!(c.epoch, epoch, "{what}");
    assert_eq!(
        names(dir),
        [
            ".lock",
            "checkpoint.safetensors",
            "metrics.csv",
            "metrics.json"
        ],
        "{what}: a failed write left something behind"
    );
}

/// The run's `error: ` line.
fn error_line(stderr: &str) -> &str {
    let e = stderr
        .lines()
        .find(|l| l.starts_with("error: "))
        .unwrap_or_else(|| panic!("no error line in:\n{stderr}"));
    eprintln!("{e}");
    e
}

/// A tmpfs of `bytes` at `dir`, unmounted on drop (a failing test included).
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, bytes: u64) -> Result<Tmpfs, String> {
        std::fs::create_dir_all(dir).unwrap();
        let o = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={bytes}"), "tmpfs"])
            .arg(dir)
            .output()
            .map_err(|e| format!("cannot run mount: {e}"))?;
        if !o.status.success() {
            return Err(String::from_utf8_lossy(&o.stderr).trim().to_string());
        }
        Ok(Tmpfs(dir.to_path_buf()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

/// A file of `bytes` zero bytes.
fn ballast(path: &Path, bytes: u64) {
    let mut f = std::fs::File::create(path).unwrap();
    let chunk = vec![0u8; 1 << 20];
    let mut left = bytes;
    while left > 0 {
        let n = left.min(chunk.len() as u64) as usize;
        f.write_all(&chunk[..n]).unwrap();
        left -= n as u64;
    }
    f.sync_all().unwrap();
}

#[test]
fn a_disk_filling_up_during_the_second_checkpoint_stops_the_run_and_resume_ends_like_an_unbroken_one(
) {
    let ck_bytes = std::fs::metadata(unbroken().join("checkpoint.safetensors"))
        .unwrap()
        .len();
    // 2.5 checkpoints of room, one taken by a ballast file: the first checkpoint and the
    // metrics fit, the second checkpoint's temporary file (the first is still there) does not.
    let root = tmp("tmpfs");
    let fs = match Tmpfs::mount(&root, ck_bytes * 5 / 2) {
        Ok(fs) => fs,
        // CI runs as root where mounting works: there a refusal fails rather than skips.
        Err(e) if std::env::var("CI").as_deref() != Ok("true") => {
            eprintln!(
                "!!!!!!!!!! NOT RUN: mounting a tmpfs was refused ({e}); the disk-full case is \
                 held only by the RLIMIT_FSIZE test here (CI=true fails instead) !!!!!!!!!!"
            );
            return;
        }
        Err(e) => panic!("cannot mount a tmpfs for the disk-full test (run as root): {e}"),
    };
    ballast(&fs.0.join("ballast"), ck_bytes);
    let dir = fs.0.join("run");
    let mut child = bin()
        .args(train_args(scene(), &dir, &["--checkpoint-every", "0"]))
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut stderr = String::new();
    let mut before = None;
    for l in lines.by_ref().map_while(Result::ok) {
        // Epoch 1's checkpoint and metrics are complete once epoch 2 trains.
        if l == "trace: step 2 1" {
            before = Some(snapshot(&dir));
        }
        stderr += &l;
        stderr.push('\n');
    }
    let status = child.wait().unwrap();
    let before = before.unwrap_or_else(|| panic!("the run never reached epoch 2:\n{stderr}"));
    assert!(!status.success(), "the run did not fail on a full disk");
    let e = error_line(&stderr);
    let ck = dir.join("checkpoint.safetensors");
    let staged = format!(
        "cannot write {}",
        dir.join(".checkpoint.safetensors.").display()
    );
    assert!(
        e.contains(&format!("{}: save failed: ", ck.display()))
            && e.contains(&staged)
            && e.ends_with("No space left on device (os error 28)"),
        "{e}"
    );
    assert!(
        stderr.contains("trace: checkpoint begin 2 end"),
        "the run failed before its second checkpoint:\n{stderr}"
    );
    assert_intact(&dir, &before, 1, "a full disk");
    // Space freed, the run resumes and ends as if nothing had happened.
    std::fs::remove_file(fs.0.join("ballast")).unwrap();
    assert_ok(&train(scene(), &dir, &["--resume"]));
    assert_same_as_unbroken(&dir, "resumed after a full disk");
}

#[test]
fn a_file_size_limit_during_a_checkpoint_stops_the_run_and_resume_ends_like_an_unbroken_one() {
    let dir = tmp("fsize");
    // Epoch 1 complete: the folder's first end-of-epoch checkpoint and metrics.
    kills::epoch_1_done(&dir);
    let before = snapshot(&dir);
    let ck = dir.join("checkpoint.safetensors");
    let half_ck_kib = std::fs::metadata(&ck).unwrap().len() / 2048;
    // SIGXFSZ ignored, so a write past the limit fails with EFBIG instead of killing the run.
    let o = Command::new("bash")
        .args([
            "-c",
            "trap '' XFSZ && ulimit -f \"$1\" && shift && exec \"$@\"",
            "bash",
            &half_ck_kib.to_string(),
            env!("CARGO_BIN_EXE_lieposenet"),
        ])
        .args(train_args(scene(), &dir, &["--resume"]))
        .env("LIEPOSENET_TRACE", "1")
        .output()
        .unwrap_or_else(|e| panic!("cannot run bash to limit the file size: {e}"));
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "the run did not fail:\n{stderr}");
    let e = error_line(&stderr);
    let staged = format!(
        "cannot write {}",
        dir.join(".checkpoint.safetensors.").display()
    );
    assert!(
        e.contains(&format!("{}: save failed: ", ck.display()))
            && e.contains(&staged)
            && e.ends_with("File too large (os error 27)"),
        "{e}"
    );
    assert_intact(&dir, &before, 1, "a file size limit");
    assert_ok(&train(scene(), &dir, &["--resume"]));
    assert_same_as_unbroken(&dir, "resumed after a file size limit");
}

#[test]
fn each_failing_step_of_an_atomic_write_is_named_and_keeps_the_previous_file() {
    let dir = tmp("injected");
    kills::epoch_1_done(&dir);
    let before = snapshot(&dir);
    let ck = dir.join("checkpoint.safetensors");
    let tmp_of = |f: &str| dir.join(format!(".{f}.")).display().to_string();
    // Each resumed run fails at its first write of the file: the metrics are rewritten as the
    // run starts, the checkpoint after step 2.
    let cases = [
        (
            "create",
            "checkpoint.safetensors",
            "cannot create temporary file",
        ),
        ("write", "checkpoint.safetensors", "cannot write"),
        ("flush", "checkpoint.safetensors", "cannot flush"),
        ("fsync", "checkpoint.safetensors", "cannot fsync"),
        ("rename", "checkpoint.safetensors", "cannot rename"),
        ("rename", "metrics.json", "cannot rename"),
    ];
    for (step, file, says) in cases {
        let fault = format!("{step} {file}");
        let o = bin()
            .args(train_args(scene(), &dir, &["--resume"]))
            .env("LIEPOSENET_FAULT", &fault)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success(),
            "{fault}: the run ended despite the fault:\n{stderr}"
        );
        let e = error_line(&stderr);
        let want = format!(
            "{}: save failed: {says} {}",
            dir.join(file).display(),
            tmp_of(file)
        );
        assert!(e.contains(&want), "{fault}: want `{want}` in:\n{e}");
        assert!(
            e.ends_with(&format!("fault injected by LIEPOSENET_FAULT={fault}")),
            "{fault}: {e}"
        );
        assert_intact(&dir, &before, 1, &fault);
    }
    assert!(ck.exists());
    assert_ok(&train(scene(), &dir, &["--resume"]));
    assert_same_as_unbroken(&dir, "resumed after the injected faults");
}
