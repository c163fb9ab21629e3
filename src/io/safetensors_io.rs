//! safetensors files of our f32 tensors.
//!
//! Reading goes through the `safetensors` crate, which validates the header, offsets and sizes.
//! Writing is our own few lines on the same format so that tensors are laid out in the order
//! given (the crate sorts them by dtype and name); reading returns them in data-offset order, so
//! a save/load round trip keeps the caller's order (e.g. torchvision's module order).

use safetensors::tensor::{Dtype, SafeTensorError};
use safetensors::SafeTensors;
use std::borrow::Borrow;
use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::Path;

use super::dtype::DType;
use super::error::{IoError, WriteError};
use super::fs::{read_file, write_atomic};
use super::named::{Metadata, NamedTensors};
use crate::Tensor;

/// Saves `tensors` (as F32, in the given order) and `metadata` to `path` atomically: a failure
/// at any point leaves an existing file at `path` untouched.
pub fn save_safetensors<S: AsRef<str>, T: Borrow<Tensor>>(
    path: &Path,
    tensors: &[(S, T)],
    metadata: &BTreeMap<String, String>,
) -> Result<(), IoError> {
    let header = header_bytes(tensors, metadata).map_err(|problem| IoError::Unwritable {
        path: path.display().to_string(),
        problem,
    })?;
    write_atomic(path, |w| write_body(w, &header, tensors))
}

/// Serialises to bytes in memory (same layout as [`save_safetensors`]).
pub fn safetensors_to_bytes<S: AsRef<str>, T: Borrow<Tensor>>(
    tensors: &[(S, T)],
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, IoError> {
    let header = header_bytes(tensors, metadata).map_err(|problem| IoError::Unwritable {
        path: String::new(),
        problem,
    })?;
    let mut out = Vec::new();
    write_body(&mut out, &header, tensors).expect("writing to memory cannot fail");
    Ok(out)
}

fn header_bytes<S: AsRef<str>, T: Borrow<Tensor>>(
    tensors: &[(S, T)],
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>, WriteError> {
    let json = |e: serde_json::Error| WriteError::Json(e.to_string());
    let mut map = serde_json::Map::new();
    if !metadata.is_empty() {
        map.insert(
            "__metadata__".into(),
            serde_json::to_value(metadata).map_err(json)?,
        );
    }
    let mut seen = HashSet::new();
    let mut offset = 0usize;
    for (name, t) in tensors {
        let (name, t) = (name.as_ref(), t.borrow());
        if name == "__metadata__" {
            return Err(WriteError::ReservedName);
        }
        if !seen.insert(name) {
            return Err(WriteError::DuplicateName(name.into()));
        }
        let end = offset + 4 * t.len();
        map.insert(
            name.to_string(),
            serde_json::json!({"dtype": "F32", "shape": t.shape(), "data_offsets": [offset, end]}),
        );
        offset = end;
    }
    let mut header = serde_json::to_vec(&serde_json::Value::Object(map)).map_err(json)?;
    // Pad with spaces to a multiple of 8 so the data starts aligned, as the reference writer does.
    while header.len() % 8 != 0 {
        header.push(b' ');
    }
    Ok(header)
}

fn write_body<S: AsRef<str>, T: Borrow<Tensor>>(
    w: &mut dyn Write,
    header: &[u8],
    tensors: &[(S, T)],
) -> std::io::Result<()> {
    w.write_all(&(header.len() as u64).to_le_bytes())?;
    w.write_all(header)?;
    let mut buf = Vec::with_capacity(4 * 4096);
    for (_, t) in tensors {
        for chunk in t.borrow().data().chunks(4096) {
            buf.clear();
            buf.extend(chunk.iter().flat_map(|v| v.to_le_bytes()));
            w.write_all(&buf)?;
        }
    }
    Ok(())
}

/// Loads every tensor (in file order, converted to f32) and the metadata of a safetensors file.
/// F32, F16, BF16 and F64 are accepted, and integer/bool tensors are converted too.
pub fn load_safetensors(path: &Path) -> Result<(NamedTensors, Metadata), IoError> {
    let bytes = read_file(path)?;
    parse_safetensors_bytes(&bytes, &path.display().to_string())
}

/// [`load_safetensors`] on bytes in memory; `name_for_errors` stands in for the file name.
pub fn parse_safetensors_bytes(
    bytes: &[u8],
    name_for_errors: &str,
) -> Result<(NamedTensors, Metadata), IoError> {
    let name = name_for_errors;
    let (n, meta) = SafeTensors::read_metadata(bytes).map_err(|e| IoError::Safetensors {
        path: name.into(),
        reason: explain(&e, bytes),
    })?;
    let data = &bytes[8 + n..];
    let mut infos: Vec<_> = meta.tensors().into_iter().collect();
    infos.sort_by_key(|(_, info)| info.data_offsets);
    let mut out = Vec::with_capacity(infos.len());
    for (tname, info) in infos {
        let raw = &data[info.data_offsets.0..info.data_offsets.1];
        let values = element_type(info.dtype)
            .map(|d| d.decode(raw, false))
            .ok_or_else(|| IoError::UnsupportedDtype {
                path: name.into(),
                tensor: tname.clone(),
                dtype: format!("{:?}", info.dtype),
            })?;
        let t = Tensor::new(&info.shape, values).map_err(|reason| IoError::BadTensor {
            path: name.into(),
            tensor: tname.clone(),
            reason,
        })?;
        out.push((tname, t));
    }
    let metadata = meta
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    Ok((out, metadata))
}

/// A message a person can act on, with the numbers that disagree where we have them.
fn explain(e: &SafeTensorError, bytes: &[u8]) -> String {
    let declared = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
    match e {
        SafeTensorError::HeaderTooSmall => {
            format!(
                "only {} bytes, shorter than the 8-byte header length",
                bytes.len()
            )
        }
        SafeTensorError::InvalidHeaderLength => format!(
            "header length field says {} bytes but the file has only {} (truncated?)",
            declared.unwrap_or(0),
            bytes.len()
        ),
        SafeTensorError::HeaderTooLarge => {
            format!(
                "header length {} is implausibly large",
                declared.unwrap_or(0)
            )
        }
        SafeTensorError::InvalidHeader => "header is not UTF-8".into(),
        SafeTensorError::InvalidHeaderStart | SafeTensorError::InvalidHeaderDeserialization => {
            "header is not valid safetensors JSON".into()
        }
        SafeTensorError::MetadataIncompleteBuffer => {
            let n = declared.unwrap_or(0) as usize;
            let present = bytes.len().saturating_sub(8).saturating_sub(n);
            match bytes
                .get(8..8usize.saturating_add(n))
                .and_then(claimed_data_len)
            {
                Some(c) if c > present => format!(
                    "the header claims {c} bytes of tensor data but the file holds {present} \
                     (truncated?)"
                ),
                Some(c) => format!(
                    "the header claims {c} bytes of tensor data but the file holds {present} \
                     (trailing garbage?)"
                ),
                None => "the header's tensors do not match the data present".into(),
            }
        }
        SafeTensorError::InvalidOffset(t) => {
            format!("tensor `{t}` has data offsets that overlap or leave a gap")
        }
        SafeTensorError::TensorInvalidInfo => {
            "a tensor's byte range does not match its shape and dtype".into()
        }
        SafeTensorError::ValidationOverflow => "a tensor's shape overflows".into(),
        other => format!("{other:?}"),
    }
}

/// The end of the last tensor's data according to a (valid JSON) header.
fn claimed_data_len(header: &[u8]) -> Option<usize> {
    let v: serde_json::Value = serde_json::from_slice(header).ok()?;
    v.as_object()?
        .iter()
        .filter(|(k, _)| k.as_str() != "__metadata__")
        .filter_map(|(_, t)| t.get("data_offsets")?.get(1)?.as_u64())
        .max()
        .map(|m| m as usize)
}

/// Our element type for a safetensors dtype we can convert to f32.
fn element_type(dtype: Dtype) -> Option<DType> {
    Some(match dtype {
        Dtype::F32 => DType::F32,
        Dtype::F16 => DType::F16,
        Dtype::BF16 => DType::BF16,
        Dtype::F64 => DType::F64,
        Dtype::I64 => DType::I64,
        Dtype::U64 => DType::U64,
        Dtype::I32 => DType::I32,
        Dtype::U32 => DType::U32,
        Dtype::I16 => DType::I16,
        Dtype::U16 => DType::U16,
        Dtype::I8 => DType::I8,
        Dtype::U8 => DType::U8,
        Dtype::BOOL => DType::Bool,
        _ => return None,
    })
}
