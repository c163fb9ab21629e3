//! The scratch sweep removes only the folders of test processes that are gone.

use crate::common::scratch::sweep;
use std::fs::{create_dir_all, File};
use std::time::{Duration, SystemTime};

fn root_at(base: &std::path::Path, pid: &str, old: bool) -> std::path::PathBuf {
    let d = base.join(format!("lieposenet-test-{pid}"));
    create_dir_all(&d).unwrap();
    File::create(d.join(".held")).unwrap();
    if old {
        let t = SystemTime::now() - Duration::from_secs(3600);
        File::open(&d).unwrap().set_modified(t).unwrap();
    }
    d
}

#[test]
fn the_sweep_removes_only_folders_whose_owner_is_gone() {
    let base = std::env::temp_dir().join(format!("lieposenet-sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let live = root_at(&base, "1", true);
    let holder = File::open(live.join(".held")).unwrap();
    holder.try_lock().unwrap(); // a live owner, maybe in another PID namespace
    let dead = root_at(&base, "2", true);
    let young = root_at(&base, "3", false); // its owner may not have locked it yet
    let other = base.join("unrelated");
    create_dir_all(&other).unwrap();
    sweep(&base);
    assert!(live.exists(), "a held folder was swept");
    assert!(!dead.exists(), "a folder whose owner is gone was kept");
    assert!(young.exists(), "a fresh folder was swept");
    assert!(
        other.exists(),
        "a folder that is not a scratch root was swept"
    );
    drop(holder);
    std::fs::remove_dir_all(&base).unwrap();
}
