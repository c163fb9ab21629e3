//! One writer per run folder: an exclusive lock on `OUT/.lock`.
//!
//! The lock is an OS file lock (`flock` on Unix), not the file's existence: the kernel drops it
//! when the holding process exits for any reason (SIGKILL, power loss of the process, a panic),
//! so a lock left by a dead run never blocks the next one and needs no clean-up. The file holds
//! the holder's PID, host and start time, only to say in the error who holds the folder.
//!
//! Holding the lock also makes it safe to delete temporary files that a killed writer left
//! behind (`RunLock::acquire` does so), since no live process can be writing them.

use super::error::{Result, RunError};
use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::Path;

/// Name of the lock file inside a run folder.
pub(crate) const LOCK_FILE: &str = ".lock";

/// An exclusive hold on a run folder, released on drop (or by the OS when the process dies).
#[derive(Debug)]
pub(crate) struct RunLock {
    file: File,
}

impl RunLock {
    /// Creates `dir` if needed and takes its lock, or fails naming the process that holds it.
    /// On success, removes temporary files (`.NAME.PID.N.tmp`) that killed writers left behind.
    pub fn acquire(dir: &Path) -> Result<RunLock> {
        fs::create_dir_all(dir).map_err(file_error(dir, "cannot create the run folder"))?;
        let path = dir.join(LOCK_FILE);
        // Opening follows links, and taking the lock truncates and writes the file: a link here
        // would have it write through to whatever it points at.
        if fs::symlink_metadata(&path).is_ok_and(|m| m.file_type().is_symlink()) {
            return Err(RunError::LockIsLink { path });
        }
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(file_error(&path, "cannot open the lock file"))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                return Err(RunError::InUse {
                    dir: dir.to_path_buf(),
                    holder: if holder.is_empty() {
                        "holder unknown".to_string()
                    } else {
                        holder.to_string()
                    },
                });
            }
            Err(TryLockError::Error(e)) => {
                return Err(RunError::Lock { path, reason: e });
            }
        }
        let who = format!(
            "pid {} on {}, started {} s after the Unix epoch",
            std::process::id(),
            hostname(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0)
        );
        file.set_len(0)
            .and_then(|_| file.seek(SeekFrom::Start(0)))
            .and_then(|_| file.write_all(who.as_bytes()))
            .and_then(|_| file.flush())
            .map_err(file_error(&path, "cannot write the lock file"))?;
        remove_stale_temporaries(dir)?;
        Ok(RunLock { file })
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Empty the holder line first so a reader never sees a stale PID as the holder.
        let _ = self.file.set_len(0);
        let _ = self.file.unlock();
    }
}

/// Deletes `.*.tmp` files in `dir`: the half-written outputs of [`crate::io::write_atomic`] in a
/// process that was killed before its rename. Only call this while holding the folder's lock.
fn remove_stale_temporaries(dir: &Path) -> Result<()> {
    let entries = fs::read_dir(dir).map_err(file_error(dir, "cannot list the folder"))?;
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        if name.starts_with('.') && name.ends_with(".tmp") && e.path().is_file() {
            let path = e.path();
            fs::remove_file(&path)
                .map_err(file_error(&path, "cannot remove a stale temporary file"))?;
        }
    }
    Ok(())
}

/// The error of a failed `action` on `path`.
fn file_error<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> RunError + 'a {
    move |source| RunError::File {
        path: path.to_path_buf(),
        action,
        source,
    }
}

fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| fs::read_to_string("/etc/hostname"))
        .map(|s| s.trim().to_string())
        .ok()
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "this host".into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("lieposenet-lock-{}-{name}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn second_holder_is_refused_and_names_the_first() {
        let d = tmp("second");
        let a = RunLock::acquire(&d).unwrap();
        let e = RunLock::acquire(&d).unwrap_err().to_string();
        assert!(e.contains("in use by another training run"), "{e}");
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        assert!(e.starts_with(&d.display().to_string()), "{e}");
        drop(a);
        // Released on drop: the next run gets it.
        let _b = RunLock::acquire(&d).unwrap();
    }

    #[test]
    fn lock_file_left_by_a_dead_process_does_not_block() {
        let d = tmp("stale");
        fs::create_dir_all(&d).unwrap();
        // What a SIGKILLed run leaves: the file with its holder line, but no OS lock.
        fs::write(d.join(LOCK_FILE), "pid 999999 on elsewhere, started 0 s").unwrap();
        fs::write(d.join(".checkpoint.safetensors.999999.0.tmp"), b"half").unwrap();
        fs::write(d.join("metrics.json"), b"{}").unwrap();
        let _held = RunLock::acquire(&d).unwrap();
        let holder = fs::read_to_string(d.join(LOCK_FILE)).unwrap();
        assert!(
            holder.starts_with(&format!("pid {} ", std::process::id())),
            "{holder}"
        );
        assert!(!d.join(".checkpoint.safetensors.999999.0.tmp").exists());
        assert!(d.join("metrics.json").exists(), "only temporaries go");
    }
}
