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
mod fs;
mod named;
mod pickle;
pub mod pth;
mod pth_write;
pub mod safetensors_io;

pub use checkpoint::Checkpoint;
pub use error::{CheckpointError, IoError, PthError, WriteError};
pub(crate) use fs::read_file;
pub use fs::write_atomic;
pub use named::{Metadata, NamedTensors};
pub use pickle::PickleError;
pub use pth::{
    load_pth, load_pth_key, load_pth_with, parse_pth_bytes, parse_pth_bytes_key,
    parse_pth_bytes_with, Globals,
};
pub use pth_write::{pth_to_bytes, save_pth};
pub use safetensors_io::{load_safetensors, parse_safetensors_bytes, save_safetensors};

use std::path::Path;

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
