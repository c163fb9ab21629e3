//! Symbolic links in and as the run folder (docs/guide.md, the run folder): a linked folder is
//! used as its target; a linked file in it is read through but replaced by the atomic save,
//! never written through; a linked lock file is refused.

use super::*;
use std::os::unix::fs::symlink;

fn is_link(p: &Path) -> bool {
    std::fs::symlink_metadata(p)
        .unwrap()
        .file_type()
        .is_symlink()
}

/// `eval`'s tables for run folder `run`.
fn eval(run: &Path, extra: &[&str]) -> String {
    let o = bin()
        .arg("eval")
        .arg(run)
        .args(["--threads", "1"])
        .args(extra)
        .output()
        .unwrap();
    assert_ok(&o);
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn a_linked_run_folder_works_like_its_target() {
    // Both named `run`, as eval names a run by its folder.
    let real = tmp("link-target").join("run");
    std::fs::create_dir(&real).unwrap();
    let links = tmp("links");
    let link = links.join("run");
    symlink(&real, &link).unwrap();
    assert_ok(&train(scene(), &link, &["--epochs", "1"]));
    assert_ok(&train(scene(), &link, &["--resume"]));
    assert_same_as_unbroken(&link, "trained through a linked run folder");
    eval(&link, &["--uncertainty"]);
    assert!(is_link(&link), "the link was replaced");
    assert_eq!(names(&links), ["run"]);
    assert_eq!(
        names(&real),
        [
            ".lock",
            "checkpoint.safetensors",
            "metrics.csv",
            "metrics.json",
            "uncertainty.json",
            "uncertainty_frames.csv"
        ]
    );
    assert_eq!(eval(&link, &[]), eval(&real, &[]));
}

#[test]
fn a_linked_checkpoint_is_read_through_and_replaced_not_written_through() {
    // Epoch 1's files, kept in a folder of their own outside the run folder.
    let outside = tmp("link-outside");
    crate::kills::epoch_1_done(&outside);
    std::fs::remove_file(outside.join(".lock")).unwrap();
    let kept: Vec<(String, Vec<u8>)> = names(&outside)
        .into_iter()
        .map(|n| {
            let b = std::fs::read(outside.join(&n)).unwrap();
            (n, b)
        })
        .collect();
    // The run folder holds only links to them.
    let dir = tmp("linked-files");
    for (n, _) in &kept {
        symlink(outside.join(n), dir.join(n)).unwrap();
    }
    let o = train(scene(), &dir, &["--resume"]);
    assert_ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !err.contains("trace: step 1 ") && err.contains("trace: step 2 1"),
        "the run did not resume from the linked checkpoint:\n{err}"
    );
    // The links were replaced by the run's own files; their targets are as they were, and
    // nothing appeared beside them.
    for (n, b) in &kept {
        assert!(!is_link(&dir.join(n)), "{n} is still a link");
        assert!(
            std::fs::read(outside.join(n)).unwrap() == *b,
            "{n} was written through its link"
        );
    }
    let kept_names: Vec<&str> = kept.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(names(&outside), kept_names);
    assert_eq!(
        names(&dir),
        [
            ".lock",
            "checkpoint.safetensors",
            "metrics.csv",
            "metrics.json"
        ]
    );
    assert_same_as_unbroken(&dir, "resumed from a linked checkpoint");
}

#[test]
fn a_linked_lock_file_is_refused_and_its_target_kept() {
    let outside = tmp("lock-outside");
    let victim = outside.join("notes.txt");
    std::fs::write(&victim, "not a lock file\n").unwrap();
    let dir = tmp("linked-lock");
    symlink(&victim, dir.join(".lock")).unwrap();
    let o = train(scene(), &dir, &[]);
    assert_fails_with(
        &o,
        &format!(
            "{}: the lock file is a symbolic link",
            dir.join(".lock").display()
        ),
    );
    assert_eq!(
        std::fs::read_to_string(&victim).unwrap(),
        "not a lock file\n"
    );
    assert_eq!(names(&dir), [".lock"]);
    assert_eq!(names(&outside), ["notes.txt"]);
}
