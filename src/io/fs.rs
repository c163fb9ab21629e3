//! Whole-file reads and atomic writes, each failure naming the file.

use super::error::IoError;
use std::fs;
use std::io::{BufWriter, Write};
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
/// flushed, fsynced and renamed over `path`. If anything fails, the temporary file is removed
/// and any previous `path` is left as it was. A failure of `write` is reported with `{:#}`, so
/// an error that keeps a chain of causes shows all of them.
pub fn write_atomic<E: std::fmt::Display>(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> Result<(), E>,
) -> Result<(), IoError> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let shown = path.display().to_string();
    let Some(file_name) = path.file_name() else {
        return Err(IoError::NotAFilePath { path: shown });
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let tmp = dir.join(format!(
        ".{}.{}.{}.tmp",
        file_name.to_string_lossy(),
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let result = (|| -> Result<(), String> {
        let t = tmp.display();
        let file = fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .map_err(|e| format!("cannot create temporary file {t}: {e}"))?;
        let mut w = BufWriter::new(file);
        write(&mut w).map_err(|e| format!("{e:#}"))?;
        let file = w
            .into_inner()
            .map_err(|e| format!("cannot write {t}: {}", e.error()))?;
        // The new bytes are in the temporary file and the old target is untouched.
        crate::trace::trace(|| format!("atomic write staged {}", file_name.to_string_lossy()));
        file.sync_all()
            .map_err(|e| format!("cannot fsync {t}: {e}"))?;
        drop(file);
        fs::rename(&tmp, path).map_err(|e| format!("cannot rename {t} over the target: {e}"))?;
        // Persist the rename itself; not every platform lets a directory be fsynced.
        if let Ok(d) = fs::File::open(&dir) {
            let _ = d.sync_all();
        }
        Ok(())
    })();
    result.map_err(|reason| {
        let _ = fs::remove_file(&tmp);
        IoError::Save {
            path: shown,
            reason,
        }
    })
}
