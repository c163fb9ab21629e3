//! Whole-file reads and atomic writes, each failure naming the file.

use super::error::IoError;
use crate::trace::fault;
use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The whole file at `path`.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, IoError> {
    fs::read(path).map_err(|e| IoError::Read {
        path: path.display().to_string(),
        reason: e.to_string(),
    })
}

/// Writes `path` atomically: the bytes go to a temporary file in the same directory, which is
/// flushed, fsynced and renamed over `path`. If anything fails, the temporary file is removed,
/// any previous `path` is left as it was, and the error names the step that failed (create,
/// write, flush, fsync, rename) and the temporary file. A failure of `write` that is not the
/// disk's is reported with `{:#}`, so an error that keeps a chain of causes shows all of them.
///
/// A `path` that is a symbolic link is replaced by the new file, not written through: the
/// temporary file sits beside the link and the rename replaces the link itself, so the file it
/// pointed to is left untouched and nothing is created where it points.
pub fn write_atomic<E: std::fmt::Display>(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> Result<(), E>,
) -> Result<(), IoError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let shown = path.display().to_string();
    let Some(file_name) = path.file_name() else {
        return Err(IoError::NotAFilePath { path: shown });
    };
    // The link's own folder, never its target's (no canonicalising).
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = file_name.to_string_lossy();
    let tmp = dir.join(format!(
        ".{name}.{}.{}.tmp",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    stage_and_rename(&tmp, path, &dir, &name, write).map_err(|reason| {
        let _ = fs::remove_file(&tmp);
        IoError::Save {
            path: shown,
            reason,
        }
    })
}

/// `f`, unless `LIEPOSENET_FAULT` makes `step` of writing `name` fail.
fn step<T>(step: &str, name: &str, f: impl FnOnce() -> io::Result<T>) -> io::Result<T> {
    fault(|| format!("{step} {name}"))?;
    f()
}

/// The steps of [`write_atomic`]; the error says which failed.
fn stage_and_rename<E: std::fmt::Display>(
    tmp: &Path,
    path: &Path,
    dir: &Path,
    name: &str,
    write: impl FnOnce(&mut dyn Write) -> Result<(), E>,
) -> Result<(), String> {
    let t = tmp.display();
    // create_new: a link planted at the temporary name is refused, not followed.
    let file = step("create", name, || {
        fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(tmp)
    })
    .map_err(|e| format!("cannot create temporary file {t}: {e}"))?;
    let mut w = BufWriter::new(Staged {
        file,
        name,
        failed: None,
    });
    if let Err(e) = write(&mut w) {
        // The disk's failure names the file and the step; the writer's own refusal speaks
        // for itself.
        return Err(match w.get_mut().failed.take() {
            Some(disk) => format!("cannot write {t}: {disk}"),
            None => format!("{e:#}"),
        });
    }
    step("flush", name, || w.flush()).map_err(|e| format!("cannot flush {t}: {e}"))?;
    let file = w
        .into_inner()
        .map_err(|e| format!("cannot flush {t}: {}", e.error()))?
        .file;
    // The new bytes are in the temporary file and the old target is untouched.
    crate::trace::trace(|| format!("atomic write staged {name}"));
    step("fsync", name, || file.sync_all()).map_err(|e| format!("cannot fsync {t}: {e}"))?;
    drop(file);
    step("rename", name, || fs::rename(tmp, path))
        .map_err(|e| format!("cannot rename {t} over {name}: {e}"))?;
    // Persist the rename itself; not every platform lets a directory be fsynced.
    if let Ok(d) = fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// The temporary file under the buffer, keeping the first error the disk gave.
struct Staged<'a> {
    file: fs::File,
    name: &'a str,
    failed: Option<io::Error>,
}

impl Write for Staged<'_> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let r = step("write", self.name, || self.file.write(buf));
        self.keep(r)
    }
    fn flush(&mut self) -> io::Result<()> {
        let r = self.file.flush();
        self.keep(r)
    }
}

impl Staged<'_> {
    /// `r`, with its error (the first of this file) kept for the message.
    fn keep<T>(&mut self, r: io::Result<T>) -> io::Result<T> {
        r.inspect_err(|e| {
            // An interrupted call is retried by the writer: not a failure.
            if e.kind() != io::ErrorKind::Interrupted {
                let kept = io::Error::new(e.kind(), e.to_string());
                self.failed.get_or_insert(kept);
            }
        })
    }
}
