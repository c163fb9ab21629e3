//! Reading and writing weights: PyTorch `.pth` import, safetensors, and training checkpoints.
//!
//! - [`pth`]: `torch.save` zip archives, parsed by our own pickle interpreter (`pickle`).
//! - `pth_write`: state dicts written as `torch.save` zip archives (`torch.load` reads them).
//! - [`safetensors_io`]: safetensors files of our f32 tensors, written atomically.
//! - [`checkpoint`]: model + loss parameters + Adam state + epoch/config in one safetensors file.
//! - [`load_weights`]: any of the three, decided by the file's content, not its extension.

pub mod checkpoint;
mod dtype;
mod error;
mod pickle;
pub mod pth;
mod pth_write;
pub mod safetensors_io;

pub use checkpoint::Checkpoint;
pub use error::{CheckpointError, IoError, PthError, WriteError};
pub use pickle::PickleError;
pub use pth::{
    load_pth, load_pth_key, load_pth_with, parse_pth_bytes, parse_pth_bytes_key,
    parse_pth_bytes_with, Globals,
};
pub use pth_write::{pth_to_bytes, save_pth};
pub use safetensors_io::{load_safetensors, parse_safetensors_bytes, save_safetensors};

use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::Tensor;

/// Tensors with their names, in file order.
pub type NamedTensors = Vec<(String, Tensor)>;
/// safetensors string metadata.
pub type Metadata = std::collections::BTreeMap<String, String>;

/// Model weights from a `.pth` state dict, a plain safetensors state dict, or a [`Checkpoint`]
/// (its `model` tensors), recognised by content: a zip magic means `.pth`, an 8-byte length
/// followed by `{` means safetensors.
pub fn load_weights(path: &Path) -> Result<NamedTensors, IoError> {
    load_weights_with(path, Globals::StateDictOnly)
}

/// [`load_weights`] with a choice of the pickle [`Globals`] a `.pth` may name.
pub fn load_weights_with(path: &Path, globals: Globals) -> Result<NamedTensors, IoError> {
    let bytes = read_file(path)?;
    parse_weights_bytes_with(&bytes, &path.display().to_string(), globals)
}

/// [`load_weights`] on bytes already in memory; `name` is used in error messages.
pub fn parse_weights_bytes(bytes: &[u8], name: &str) -> Result<NamedTensors, IoError> {
    parse_weights_bytes_with(bytes, name, Globals::StateDictOnly)
}

/// [`load_weights_with`] on bytes already in memory.
pub fn parse_weights_bytes_with(
    bytes: &[u8],
    name: &str,
    globals: Globals,
) -> Result<NamedTensors, IoError> {
    if bytes.starts_with(b"PK") || pth::is_legacy_pth(bytes) {
        return parse_pth_bytes_with(bytes, name, None, globals);
    }
    if bytes.len() >= 9 && bytes[8] == b'{' {
        let (tensors, meta) = parse_safetensors_bytes(bytes, name)?;
        if checkpoint::is_checkpoint_metadata(&meta) {
            return Ok(Checkpoint::from_parts(tensors, &meta, name)?.model);
        }
        return Ok(tensors);
    }
    if bytes.is_empty() {
        return Err(IoError::Empty { path: name.into() });
    }
    Err(IoError::UnknownFormat {
        path: name.into(),
        head: bytes[..bytes.len().min(8)].to_vec(),
    })
}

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
