//! PyTorch `.pth` import without Python.
//!
//! `torch.save` (PyTorch ≥ 1.6) writes a zip archive: `<folder>/data.pkl` is a pickle of the
//! object whose tensors refer to storages by key (persistent ids); each storage's raw bytes are
//! `<folder>/data/<key>`, in the byte order named by `<folder>/byteorder` (little if absent).
//! The legacy pre-1.6 format (a bare pickle stream) is recognised and refused with a clear error.
//!
//! Every tensor is converted to a contiguous f32 [`Tensor`], whatever its dtype, storage offset
//! or strides. Hostile input cannot make us panic or allocate more than the archive's own
//! content implies: lengths are checked against the bytes present before anything is reserved.

use std::collections::HashMap;
use std::io::{Cursor, Read};
use std::path::Path;

use super::error::{IoError, PthError, WRAPPER_KEYS};
use super::fs::read_file;
use super::named::NamedTensors;
use super::pickle::{self, Object, Pickle, TensorRef, Value};
use crate::Tensor;

/// The state dict in a `.pth` file, in file order. If the top level holds no tensors, the first
/// of `WRAPPER_KEYS` present is descended into. Entries that are not tensors are skipped.
pub fn load_pth(path: &Path) -> Result<NamedTensors, IoError> {
    let bytes = read_file(path)?;
    parse_pth_bytes(&bytes, &path.display().to_string())
}

/// Like [`load_pth`] but takes the dict at `key`: `"state_dict"`, or a `/`-separated path into
/// nested dicts such as `"checkpoint/model"`. An empty key means the top level.
pub fn load_pth_key(path: &Path, key: &str) -> Result<NamedTensors, IoError> {
    let bytes = read_file(path)?;
    parse_pth_bytes_key(&bytes, &path.display().to_string(), Some(key))
}

/// [`load_pth`] on bytes in memory (the fuzz target's entry point); `name_for_errors` stands in
/// for the file name in messages.
pub fn parse_pth_bytes(bytes: &[u8], name_for_errors: &str) -> Result<NamedTensors, IoError> {
    parse_pth_bytes_key(bytes, name_for_errors, None)
}

/// [`load_pth_key`] on bytes in memory; `key: None` selects automatically like [`load_pth`].
pub fn parse_pth_bytes_key(
    bytes: &[u8],
    name_for_errors: &str,
    key: Option<&str>,
) -> Result<NamedTensors, IoError> {
    parse_pth_bytes_with(bytes, name_for_errors, key, Globals::StateDictOnly)
}

/// Which pickle globals (the classes and functions a pickle names) a `.pth` may mention.
///
/// Our interpreter never executes anything, but a file that names `os.system` or
/// `builtins.eval` was not written as a plain state dict, and PyTorch's `weights_only` loader
/// refuses it. By default we do the same, naming the globals; [`Globals::Any`] reads the
/// tensors anyway (the foreign objects stay inert placeholders).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Globals {
    /// Only what `torch.save(model.state_dict())` writes (see `is_state_dict_global`).
    #[default]
    StateDictOnly,
    /// Any global; unknown objects are skipped.
    Any,
}

/// The globals a state dict needs: `collections.OrderedDict`, torch's tensor and parameter
/// rebuild functions, `torch.nn.parameter.Parameter`, `torch.Tensor`, `torch.Size`,
/// `torch.device` and the storage classes (`torch.FloatStorage`, …, `torch.UntypedStorage`).
pub(crate) fn is_state_dict_global(module: &str, name: &str) -> bool {
    match module {
        "collections" => name == "OrderedDict",
        "torch._utils" => matches!(
            name,
            "_rebuild_tensor"
                | "_rebuild_tensor_v2"
                | "_rebuild_parameter"
                | "_rebuild_parameter_with_state"
        ),
        "torch._tensor" => name == "_rebuild_from_type_v2",
        "torch.nn.parameter" => name == "Parameter",
        "torch.storage" => matches!(name, "UntypedStorage" | "TypedStorage"),
        "torch" => {
            matches!(name, "Tensor" | "Size" | "device")
                || (name.ends_with("Storage")
                    && name.len() > "Storage".len()
                    && name.bytes().all(|b| b.is_ascii_alphanumeric()))
        }
        _ => false,
    }
}

/// [`parse_pth_bytes_key`] with a choice of [`Globals`].
pub fn parse_pth_bytes_with(
    bytes: &[u8],
    name_for_errors: &str,
    key: Option<&str>,
    globals: Globals,
) -> Result<NamedTensors, IoError> {
    parse(bytes, key, globals).map_err(|problem| IoError::Pth {
        path: name_for_errors.into(),
        problem: Box::new(problem),
    })
}

/// [`load_pth_key`] (`key: None` selects automatically) with a choice of [`Globals`].
pub fn load_pth_with(
    path: &Path,
    key: Option<&str>,
    globals: Globals,
) -> Result<NamedTensors, IoError> {
    let bytes = read_file(path)?;
    parse_pth_bytes_with(&bytes, &path.display().to_string(), key, globals)
}

/// The globals of `pk` outside [`is_state_dict_global`], as `module.name`, once each, in order.
fn foreign_globals(pk: &Pickle) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for o in &pk.objs {
        if let Object::Global { module, name } = o {
            let full = format!("{module}.{name}");
            if !is_state_dict_global(module, name) && !out.contains(&full) {
                out.push(full);
            }
        }
    }
    out
}

/// A pre-1.6 `torch.save` file: a pickle stream starting with torch's magic number.
pub(crate) fn is_legacy_pth(bytes: &[u8]) -> bool {
    // PROTO 2, LONG1 of 10 bytes: 0x1950a86a20f9469cfc6c little-endian.
    const MAGIC: [u8; 14] = [
        0x80, 0x02, 0x8a, 0x0a, 0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19,
    ];
    bytes.starts_with(&MAGIC)
}

fn parse(bytes: &[u8], key: Option<&str>, globals: Globals) -> Result<NamedTensors, PthError> {
    if bytes.is_empty() {
        return Err(PthError::Empty);
    }
    if is_legacy_pth(bytes) {
        return Err(PthError::Legacy);
    }
    if !bytes.starts_with(b"PK") {
        return Err(PthError::NotZip);
    }
    let mut zip = Archive::open(bytes)?;
    let pkl = zip.read_entry(&format!("{}data.pkl", zip.prefix))?;
    let pk = pickle::parse(&pkl).map_err(|error| PthError::Pickle {
        entry: format!("{}data.pkl", zip.prefix),
        error,
    })?;
    if globals == Globals::StateDictOnly {
        let foreign = foreign_globals(&pk);
        if !foreign.is_empty() {
            return Err(PthError::ForeignGlobals {
                entry: format!("{}data.pkl", zip.prefix),
                globals: foreign,
            });
        }
    }
    let dict = select(&pk, pk.root, key)?;
    let items = dict_items(&pk, dict).expect("select returns a dict");
    let tensors: Vec<(&str, &TensorRef)> = items
        .iter()
        .filter_map(|&(k, v)| match (pk.as_str(k), pk.obj(v)) {
            (Some(name), Some(Object::Tensor(t))) => Some((name, t)),
            _ => None,
        })
        .collect();
    let mut storages = StorageCache::default();
    let mut stored: HashMap<&str, u64> = HashMap::new();
    for (_, t) in &tensors {
        if let Some(Object::Storage { key, numel, .. }) = pk.objs.get(t.storage) {
            *storages.users.entry(key.clone()).or_insert(0) += 1;
            stored.insert(key, *numel);
        }
    }
    // Each view is copied out on its own, so views sharing one storage could decode to far
    // more than the file holds: the output may be at most twice the storages (tied weights
    // are two views of one), counted as declared (each is checked against its entry on read).
    let stored: u64 = stored.values().fold(0u64, |a, &n| a.saturating_add(n));
    storages.budget = stored.saturating_mul(2);
    storages.stored = stored;
    let mut out: Vec<(String, Tensor)> = Vec::new();
    let mut index: HashMap<String, usize> = HashMap::new();
    for (name, t) in tensors {
        let tensor = materialize(&pk, t, name, &mut zip, &mut storages)?;
        // Python dict semantics: a repeated key keeps its first position, takes the last value.
        match index.get(name) {
            Some(&i) => out[i].1 = tensor,
            None => {
                index.insert(name.to_string(), out.len());
                out.push((name.to_string(), tensor));
            }
        }
    }
    if out.is_empty() {
        return Err(PthError::NoTensors {
            keys: key_list(&pk, dict),
        });
    }
    Ok(out)
}

fn dict_items(pk: &Pickle, v: Value) -> Option<&[(Value, Value)]> {
    match pk.obj(v) {
        Some(Object::Dict(d)) => Some(d),
        _ => None,
    }
}

fn dict_get(pk: &Pickle, dict: Value, key: &str) -> Option<Value> {
    // The last occurrence wins, as in Python.
    dict_items(pk, dict)?
        .iter()
        .rev()
        .find(|(k, _)| pk.as_str(*k) == Some(key))
        .map(|&(_, v)| v)
}

fn key_list(pk: &Pickle, dict: Value) -> String {
    let items = dict_items(pk, dict).unwrap_or(&[]);
    let mut names: Vec<String> = items
        .iter()
        .take(12)
        .map(|&(k, _)| match pk.as_str(k) {
            Some(s) => format!("`{s}`"),
            None => pk.describe(k),
        })
        .collect();
    if items.len() > 12 {
        names.push(format!("… {} more", items.len() - 12));
    }
    if names.is_empty() {
        "none".into()
    } else {
        names.join(", ")
    }
}

fn has_tensor(pk: &Pickle, dict: Value) -> bool {
    dict_items(pk, dict)
        .unwrap_or(&[])
        .iter()
        .any(|&(_, v)| matches!(pk.obj(v), Some(Object::Tensor(_))))
}

/// Picks the dict holding the state dict: by explicit `/`-path, or automatically.
fn select(pk: &Pickle, root: Value, key: Option<&str>) -> Result<Value, PthError> {
    if dict_items(pk, root).is_none() {
        return Err(PthError::RootNotDict {
            found: pk.describe(root),
        });
    }
    match key {
        Some(path) => {
            let mut cur = root;
            for part in path.split('/').filter(|p| !p.is_empty()) {
                let next = dict_get(pk, cur, part).ok_or_else(|| PthError::NoKey {
                    part: part.into(),
                    path: path.into(),
                    keys: key_list(pk, cur),
                })?;
                if dict_items(pk, next).is_none() {
                    return Err(PthError::KeyNotDict {
                        part: part.into(),
                        path: path.into(),
                        found: pk.describe(next),
                    });
                }
                cur = next;
            }
            Ok(cur)
        }
        None => {
            let mut cur = root;
            // A few levels cover {"checkpoint": {"model": ...}}-style wrappers.
            for _ in 0..4 {
                if has_tensor(pk, cur) {
                    return Ok(cur);
                }
                let next = WRAPPER_KEYS
                    .iter()
                    .filter_map(|k| dict_get(pk, cur, k))
                    .find(|&v| dict_items(pk, v).is_some());
                match next {
                    Some(v) => cur = v,
                    None => break,
                }
            }
            if has_tensor(pk, cur) {
                return Ok(cur);
            }
            Err(PthError::NoStateDict {
                keys: key_list(pk, cur),
            })
        }
    }
}

/// What the entries of an archive may inflate to in all: [`INFLATE_RATIO`] × the file's size,
/// plus [`INFLATE_FLOOR`]. torch.save stores entries uncompressed (they add up to less than the
/// file); a re-zipped state dict deflates by little (float weights hardly compress). Deflate
/// itself allows ~1032:1, so without this a small file could inflate ~1000× its size, and
/// entries overlapping in the file (several directory entries over one stored range) could each
/// read the same bytes again.
pub(crate) const INFLATE_RATIO: u64 = 8;
/// Room for a tiny archive whose small entries compress well.
pub(crate) const INFLATE_FLOOR: u64 = 1 << 20;

/// The archive, its top-level folder (`"archive/"`, `"resnet34-b627a593/"`, …) and byte order.
struct Archive<'a> {
    zip: zip::ZipArchive<Cursor<&'a [u8]>>,
    prefix: String,
    big_endian: bool,
    /// The file's size, and the bytes its entries have inflated to so far.
    file_len: u64,
    inflated: u64,
}

impl<'a> Archive<'a> {
    fn open(bytes: &'a [u8]) -> Result<Archive<'a>, PthError> {
        let zip = zip::ZipArchive::new(Cursor::new(bytes))
            .map_err(|e| PthError::BadZip(e.to_string()))?;
        // data.pkl sits one folder deep; the folder name varies with how the file was saved.
        let pkl = zip
            .file_names()
            .filter(|n| {
                n.strip_suffix("data.pkl").is_some_and(|p| {
                    p.is_empty() || (p.ends_with('/') && p.matches('/').count() == 1)
                })
            })
            .min_by_key(|n| n.len())
            .map(str::to_string)
            .ok_or(PthError::NoDataPkl)?;
        let prefix = pkl[..pkl.len() - "data.pkl".len()].to_string();
        let mut a = Archive {
            zip,
            prefix,
            big_endian: false,
            file_len: bytes.len() as u64,
            inflated: 0,
        };
        let bo = format!("{}byteorder", a.prefix);
        if a.zip.index_for_name(&bo).is_some() {
            let b = a.read_entry(&bo)?;
            a.big_endian = match b.trim_ascii() {
                b"little" => false,
                b"big" => true,
                other => {
                    return Err(PthError::ByteOrder {
                        entry: bo,
                        found: String::from_utf8_lossy(&other[..other.len().min(16)]).into(),
                    })
                }
            };
        }
        Ok(a)
    }

    fn read_entry(&mut self, name: &str) -> Result<Vec<u8>, PthError> {
        let mut f = match self.zip.by_name(name) {
            Ok(f) => f,
            Err(zip::result::ZipError::FileNotFound) => {
                return Err(PthError::MissingEntry(name.into()))
            }
            Err(e) => {
                return Err(PthError::CannotOpen {
                    entry: name.into(),
                    reason: e.to_string(),
                })
            }
        };
        let size = f.size();
        // Deflate expands at most ~1032:1, so a larger claim is corrupt; bounding it also bounds
        // what a hostile header can make us allocate.
        if size
            > f.compressed_size()
                .saturating_mul(1032)
                .saturating_add(1024)
        {
            return Err(PthError::ImplausibleSize {
                entry: name.into(),
                size,
                compressed: f.compressed_size(),
            });
        }
        // Refused from the claim, before inflating anything: a claim that lies is caught below
        // within its claimed size plus one byte.
        let total = self.inflated.saturating_add(size);
        let limit = self
            .file_len
            .saturating_mul(INFLATE_RATIO)
            .saturating_add(INFLATE_FLOOR);
        if total > limit {
            return Err(PthError::InflatesPastFile {
                entry: name.into(),
                size,
                total,
                limit,
                ratio: INFLATE_RATIO,
                file: self.file_len,
                floor: INFLATE_FLOOR,
            });
        }
        self.inflated = total;
        let mut buf = Vec::new();
        // One byte past the claimed size lets the zip reader reach its end and check the CRC.
        f.by_ref()
            .take(size.saturating_add(1))
            .read_to_end(&mut buf)
            .map_err(|e| PthError::CannotReadEntry {
                entry: name.into(),
                reason: e.to_string(),
            })?;
        if buf.len() as u64 != size {
            return Err(PthError::SizeMismatch {
                entry: name.into(),
                have: buf.len(),
                size,
            });
        }
        Ok(buf)
    }
}

/// Storages converted to f32 once, shared by every view into them, and dropped after their
/// last user so peak memory stays near the size of the output.
#[derive(Default)]
struct StorageCache {
    by_key: HashMap<String, Vec<f32>>,
    users: HashMap<String, usize>,
    /// Values the views may still decode to, and what the storages declare in all.
    budget: u64,
    stored: u64,
}

fn materialize(
    pk: &Pickle,
    t: &TensorRef,
    name: &str,
    zip: &mut Archive,
    cache: &mut StorageCache,
) -> Result<Tensor, PthError> {
    let Some(Object::Storage { dtype, key, numel }) = pk.objs.get(t.storage) else {
        return Err(PthError::NoStorage {
            tensor: name.into(),
        });
    };
    let dtype = match dtype {
        Ok(d) => *d,
        Err(class) => {
            return Err(PthError::UnsupportedStorage {
                tensor: name.into(),
                class: class.clone(),
            })
        }
    };
    let n: usize = t
        .size
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| PthError::SizeOverflow {
            tensor: name.into(),
            size: t.size.clone(),
        })?;
    if n == 0 {
        return Tensor::new(&t.size, Vec::new()).map_err(|e| bad_tensor(name, e));
    }
    // Highest element index the view touches.
    let mut last = t.offset;
    for (&d, &s) in t.size.iter().zip(&t.stride) {
        last = (d - 1)
            .checked_mul(s)
            .and_then(|x| x.checked_add(last))
            .ok_or_else(|| PthError::StrideOverflow {
                tensor: name.into(),
                stride: t.stride.clone(),
            })?;
    }
    if !cache.by_key.contains_key(key) {
        let entry = format!("{}data/{key}", zip.prefix);
        let raw = zip.read_entry(&entry).map_err(|e| PthError::StorageEntry {
            key: key.clone(),
            tensor: name.into(),
            error: Box::new(e),
        })?;
        let declared = usize::try_from(*numel).unwrap_or(usize::MAX);
        let have = raw.len() / dtype.size();
        if have < declared {
            return Err(PthError::StorageTooShort {
                key: key.clone(),
                bytes: raw.len(),
                numel: declared,
                dtype: format!("{dtype:?}"),
            });
        }
        cache.by_key.insert(
            key.clone(),
            dtype.decode(&raw[..declared * dtype.size()], zip.big_endian),
        );
    }
    let data = &cache.by_key[key];
    if last >= data.len() {
        return Err(PthError::ViewPastStorage {
            tensor: name.into(),
            offset: t.offset,
            size: t.size.clone(),
            stride: t.stride.clone(),
            last,
            key: key.clone(),
            len: data.len(),
        });
    }
    if n > data.len() {
        // Only overlapping (e.g. broadcast, stride 0) views get here; state dicts have none.
        // Together with the budget above this bounds the output by the storages' size.
        return Err(PthError::OverlappingView {
            tensor: name.into(),
            numel: n,
            key: key.clone(),
            len: data.len(),
        });
    }
    cache.budget = match cache.budget.checked_sub(n as u64) {
        Some(left) => left,
        None => {
            return Err(PthError::ViewsExceedStorages {
                tensor: name.into(),
                limit: cache.stored.saturating_mul(2),
                stored: cache.stored,
            })
        }
    };
    let out = gather(data, t);
    if let Some(u) = cache.users.get_mut(key) {
        *u -= 1;
        if *u == 0 {
            cache.by_key.remove(key);
        }
    }
    Tensor::new(&t.size, out).map_err(|e| bad_tensor(name, e))
}

fn bad_tensor(name: &str, reason: String) -> PthError {
    PthError::BadTensor {
        tensor: name.into(),
        reason,
    }
}

/// Copies a strided view into a contiguous row-major buffer. The caller has checked that the
/// highest index the view reaches is inside `data` and that no dimension is 0.
fn gather(data: &[f32], t: &TensorRef) -> Vec<f32> {
    // Size-1 dims never move the position; dropping them also keeps a hostile stride on such a
    // dim out of the arithmetic below.
    let dims: Vec<(usize, usize)> = t
        .size
        .iter()
        .zip(&t.stride)
        .filter(|(&d, _)| d != 1)
        .map(|(&d, &s)| (d, s))
        .collect();
    let n: usize = dims.iter().map(|&(d, _)| d).product();
    // Row-major contiguous strides: one slice copy.
    let mut expect = 1usize;
    let contiguous = dims.iter().rev().all(|&(d, s)| {
        let ok = s == expect;
        expect = expect.saturating_mul(d);
        ok
    });
    if contiguous {
        return data[t.offset..t.offset + n].to_vec();
    }
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; dims.len()];
    let mut pos = t.offset;
    for _ in 0..n {
        out.push(data[pos]);
        // Odometer increment over the dims, last fastest. Every d >= 2 here, so d * s is at
        // most twice the (checked, in-bounds) reach (d - 1) * s and cannot overflow.
        for (i, &(d, s)) in dims.iter().enumerate().rev() {
            idx[i] += 1;
            if idx[i] < d {
                pos += s;
                break;
            }
            pos -= s * (d - 1);
            idx[i] = 0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tref(offset: usize, size: &[usize], stride: &[usize]) -> TensorRef {
        TensorRef {
            storage: 0,
            offset,
            size: size.to_vec(),
            stride: stride.to_vec(),
        }
    }

    #[test]
    fn gather_strided() {
        let data: Vec<f32> = (0..12).map(|i| i as f32).collect();
        // Transpose of a [3,4] matrix.
        let out = gather(&data, &tref(0, &[4, 3], &[1, 4]));
        assert_eq!(out, vec![0., 4., 8., 1., 5., 9., 2., 6., 10., 3., 7., 11.]);
        // Offset, contiguous.
        assert_eq!(
            gather(&data, &tref(5, &[2, 2], &[2, 1])),
            vec![5., 6., 7., 8.]
        );
        // Column slice [:, 1:3] of a [3,4] matrix, offset 1.
        assert_eq!(
            gather(&data, &tref(1, &[3, 2], &[4, 1])),
            vec![1., 2., 5., 6., 9., 10.]
        );
        // Scalar, and size-1 dims with arbitrary strides.
        assert_eq!(gather(&data, &tref(7, &[], &[])), vec![7.]);
        assert_eq!(
            gather(&data, &tref(2, &[1, 3, 1], &[usize::MAX, 2, 99])),
            vec![2., 4., 6.]
        );
        // 3-D permutation: [2,2,3] view of a [3,2,2] block with strides (2, 1, 4).
        assert_eq!(
            gather(&data, &tref(0, &[2, 2, 3], &[2, 1, 4])),
            vec![0., 4., 8., 1., 5., 9., 2., 6., 10., 3., 7., 11.]
        );
    }
}
