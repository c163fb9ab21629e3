//! PyTorch `.pth` export: a state dict that `torch.load(path, weights_only=True)` reads as an
//! `OrderedDict[str, Tensor]` of contiguous float32 tensors.
//!
//! The file is what `torch.save(state_dict)` writes (zip format, PyTorch ≥ 1.6), built by hand:
//! a zip archive, every entry stored (no compression) with its data 64-byte aligned (padding in
//! a local-header extra field, as torch's own writer does), holding
//!
//! - `archive/data.pkl`: a protocol-2 pickle of `collections.OrderedDict` whose values are
//!   `torch._utils._rebuild_tensor_v2(storage, 0, size, stride, False, OrderedDict())`, each
//!   storage a persistent id `('storage', torch.FloatStorage, key, 'cpu', numel)`;
//! - `archive/byteorder`: `little`;
//! - `archive/data/<key>`: each tensor's raw little-endian f32 bytes, keys `0`, `1`, … in order;
//! - `archive/version`: `3\n`.
//!
//! Those are the only globals the pickle names, all on `weights_only`'s allow list. torch also
//! writes `.format_version`, `.storage_alignment` and `.data/serialization_id`; none is needed
//! to load, and `.format_version` would let torch compute storage offsets from the layout its
//! own zip writer (miniz, with data descriptors) produces, which ours does not imitate. The
//! output is deterministic: the same tensors give the same bytes (fixed names, zero timestamps).
//!
//! BatchNorm `num_batches_tracked` counters are not written: our networks do not keep them, and
//! `load_state_dict` (strict or not) fills a missing one in with 0 for a dict like this, which
//! carries no `_metadata` versions.

use std::borrow::Borrow;
use std::collections::HashSet;
use std::io::Write;
use std::path::Path;

use super::error::{IoError, WriteError};
use super::fs::write_atomic;
use super::pickle::opcodes as op;
use crate::Tensor;

/// The folder every entry sits in (what `torch.save` to a buffer names it).
const ARCHIVE: &str = "archive";
/// Data alignment of every entry, as torch writes it.
const ALIGN: u64 = 64;

/// Saves `tensors` (as float32, in the given order) to `path` as a PyTorch state dict,
/// atomically: a failure at any point leaves an existing file at `path` untouched.
pub fn save_pth<S: AsRef<str>, T: Borrow<Tensor>>(
    path: &Path,
    tensors: &[(S, T)],
) -> Result<(), IoError> {
    check_names(tensors).map_err(|problem| IoError::Unwritable {
        path: path.display().to_string(),
        problem,
    })?;
    write_atomic(path, |w| write_pth(w, tensors))
}

/// The bytes [`save_pth`] writes.
pub fn pth_to_bytes<S: AsRef<str>, T: Borrow<Tensor>>(
    tensors: &[(S, T)],
) -> Result<Vec<u8>, IoError> {
    let mut out = Vec::new();
    write_pth(&mut out, tensors).map_err(|problem| IoError::Unwritable {
        path: String::new(),
        problem,
    })?;
    Ok(out)
}

fn check_names<S: AsRef<str>, T: Borrow<Tensor>>(tensors: &[(S, T)]) -> Result<(), WriteError> {
    let mut seen = HashSet::new();
    for (name, _) in tensors {
        if !seen.insert(name.as_ref()) {
            return Err(WriteError::DuplicateName(name.as_ref().into()));
        }
    }
    Ok(())
}

fn write_pth<S: AsRef<str>, T: Borrow<Tensor>>(
    w: &mut dyn Write,
    tensors: &[(S, T)],
) -> Result<(), WriteError> {
    check_names(tensors)?;
    let mut zip = ZipWriter::new(w);
    zip.entry("data.pkl", &state_dict_pickle(tensors))?;
    zip.entry("byteorder", b"little")?;
    let mut bytes = Vec::new();
    for (i, (_, t)) in tensors.iter().enumerate() {
        bytes.clear();
        bytes.extend(t.borrow().data().iter().flat_map(|v| v.to_le_bytes()));
        zip.entry(&format!("data/{i}"), &bytes)?;
    }
    zip.entry("version", b"3\n")?;
    zip.finish()
}

/// Row-major contiguous strides, as torch gives them (a size-0 dimension counts as 1).
fn contiguous_strides(shape: &[usize]) -> Vec<usize> {
    let mut strides = vec![1usize; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        strides[i] = strides[i + 1] * shape[i + 1].max(1);
    }
    strides
}

/// Memo slots for the objects every tensor repeats (written once, then fetched).
const MEMO_ORDERED_DICT: u8 = 0;
const MEMO_REBUILD: u8 = 1;
const MEMO_STORAGE_TAG: u8 = 2;
const MEMO_FLOAT_STORAGE: u8 = 3;
const MEMO_CPU: u8 = 4;

struct Pickler {
    out: Vec<u8>,
    memo: [bool; 5],
}

impl Pickler {
    fn global(&mut self, slot: u8, module: &str, name: &str) {
        self.memoized(slot, |p| {
            p.out.push(op::GLOBAL);
            for part in [module, name] {
                p.out.extend_from_slice(part.as_bytes());
                p.out.push(b'\n');
            }
        });
    }

    /// Emits `value` the first time (then BINPUT `slot`), BINGET `slot` afterwards.
    fn memoized(&mut self, slot: u8, value: impl FnOnce(&mut Pickler)) {
        if self.memo[slot as usize] {
            self.out.extend([op::BINGET, slot]);
        } else {
            value(self);
            self.out.extend([op::BINPUT, slot]);
            self.memo[slot as usize] = true;
        }
    }

    fn str(&mut self, s: &str) {
        self.out.push(op::BINUNICODE);
        self.out.extend_from_slice(&(s.len() as u32).to_le_bytes());
        self.out.extend_from_slice(s.as_bytes());
    }

    fn int(&mut self, v: usize) {
        if v < 0x100 {
            self.out.extend([op::BININT1, v as u8]);
        } else if v < 0x1_0000 {
            self.out.push(op::BININT2);
            self.out.extend_from_slice(&(v as u16).to_le_bytes());
        } else if v < 0x8000_0000 {
            self.out.push(op::BININT);
            self.out.extend_from_slice(&(v as u32).to_le_bytes());
        } else {
            // Little-endian two's complement, with a zero byte on top to keep it positive.
            let mut b = (v as u64).to_le_bytes().to_vec();
            while b.len() > 1 && b[b.len() - 1] == 0 && b[b.len() - 2] & 0x80 == 0 {
                b.pop();
            }
            if b[b.len() - 1] & 0x80 != 0 {
                b.push(0);
            }
            self.out.extend([op::LONG1, b.len() as u8]);
            self.out.extend_from_slice(&b);
        }
    }

    fn int_tuple(&mut self, v: &[usize]) {
        match v.len() {
            0 => self.out.push(op::EMPTY_TUPLE),
            n => {
                if n > 3 {
                    self.out.push(op::MARK);
                }
                for &x in v {
                    self.int(x);
                }
                self.out.push(match n {
                    1 => op::TUPLE1,
                    2 => op::TUPLE2,
                    3 => op::TUPLE3,
                    _ => op::TUPLE,
                });
            }
        }
    }

    /// `collections.OrderedDict()`.
    fn empty_ordered_dict(&mut self) {
        self.global(MEMO_ORDERED_DICT, "collections", "OrderedDict");
        self.out.extend([op::EMPTY_TUPLE, op::REDUCE]);
    }

    /// `_rebuild_tensor_v2(persistent_id(('storage', FloatStorage, key, 'cpu', numel)), 0,
    /// shape, stride, False, OrderedDict())`.
    fn tensor(&mut self, key: usize, shape: &[usize]) {
        self.global(MEMO_REBUILD, "torch._utils", "_rebuild_tensor_v2");
        self.out.push(op::MARK);
        self.out.push(op::MARK);
        self.memoized(MEMO_STORAGE_TAG, |p| p.str("storage"));
        self.global(MEMO_FLOAT_STORAGE, "torch", "FloatStorage");
        self.str(&key.to_string());
        self.memoized(MEMO_CPU, |p| p.str("cpu"));
        self.int(shape.iter().product());
        self.out.push(op::TUPLE);
        self.out.push(op::BINPERSID);
        self.int(0);
        self.int_tuple(shape);
        self.int_tuple(&contiguous_strides(shape));
        self.out.push(op::NEWFALSE);
        self.empty_ordered_dict();
        self.out.push(op::TUPLE);
        self.out.push(op::REDUCE);
    }
}

/// The pickle `torch.save` writes for an `OrderedDict` of contiguous float32 tensors whose
/// storages are keyed `0`, `1`, … in order.
fn state_dict_pickle<S: AsRef<str>, T: Borrow<Tensor>>(tensors: &[(S, T)]) -> Vec<u8> {
    let mut p = Pickler {
        out: vec![op::PROTO, 2],
        memo: [false; 5],
    };
    p.empty_ordered_dict();
    // Items in batches of 1000, as Python's pickler does.
    for (b, batch) in tensors.chunks(1000).enumerate() {
        p.out.push(op::MARK);
        for (i, (name, t)) in batch.iter().enumerate() {
            p.str(name.as_ref());
            p.tensor(b * 1000 + i, t.borrow().shape());
        }
        p.out.push(op::SETITEMS);
    }
    p.out.push(op::STOP);
    p.out
}

/// A zip archive of stored entries under `archive/`, data aligned to [`ALIGN`], streamed to
/// a plain writer (sizes and CRCs are known before each entry is written). Classic zip only:
/// offsets, sizes and the entry count must fit its 32- and 16-bit fields (4 GiB, 65535).
struct ZipWriter<'a> {
    w: &'a mut dyn Write,
    pos: u64,
    /// (name, crc32, size, local header offset) for the central directory.
    entries: Vec<(String, u32, u32, u32)>,
}

/// 1980-01-01 00:00, the earliest DOS date: fixed so that the output is deterministic.
const DOS_TIME: u16 = 0;
const DOS_DATE: u16 = (1 << 5) | 1;
/// "FB": the extra-field id torch's writer pads local headers with.
const PAD_FIELD: u16 = 0x4246;

impl<'a> ZipWriter<'a> {
    fn new(w: &'a mut dyn Write) -> ZipWriter<'a> {
        ZipWriter {
            w,
            pos: 0,
            entries: Vec::new(),
        }
    }

    fn put(&mut self, bytes: &[u8]) -> Result<(), WriteError> {
        self.w
            .write_all(bytes)
            .map_err(|e| WriteError::Io(e.to_string()))?;
        self.pos += bytes.len() as u64;
        Ok(())
    }

    fn u32_field(v: u64, what: &str) -> Result<u32, WriteError> {
        u32::try_from(v).map_err(|_| WriteError::ZipTooLarge {
            what: what.into(),
            value: v,
        })
    }

    fn entry(&mut self, name: &str, data: &[u8]) -> Result<(), WriteError> {
        let name = format!("{ARCHIVE}/{name}");
        let offset = Self::u32_field(self.pos, "archive size")?;
        let size = Self::u32_field(data.len() as u64, &format!("entry {name}"))?;
        let crc = crc32fast::hash(data);
        // Local header (30 bytes) + name + extra, then the data at a multiple of ALIGN.
        let unpadded = self.pos + 30 + name.len() as u64;
        let extra_len = if unpadded.is_multiple_of(ALIGN) {
            0
        } else {
            4 + (ALIGN - (unpadded + 4) % ALIGN) % ALIGN
        };
        let mut h = Vec::with_capacity(30 + name.len() + extra_len as usize);
        h.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        h.extend_from_slice(&20u16.to_le_bytes()); // version needed: 2.0
        h.extend_from_slice(&0u16.to_le_bytes()); // flags
        h.extend_from_slice(&0u16.to_le_bytes()); // method: stored
        h.extend_from_slice(&DOS_TIME.to_le_bytes());
        h.extend_from_slice(&DOS_DATE.to_le_bytes());
        h.extend_from_slice(&crc.to_le_bytes());
        h.extend_from_slice(&size.to_le_bytes()); // compressed size
        h.extend_from_slice(&size.to_le_bytes()); // uncompressed size
        h.extend_from_slice(&(name.len() as u16).to_le_bytes());
        h.extend_from_slice(&(extra_len as u16).to_le_bytes());
        h.extend_from_slice(name.as_bytes());
        if extra_len > 0 {
            h.extend_from_slice(&PAD_FIELD.to_le_bytes());
            h.extend_from_slice(&((extra_len - 4) as u16).to_le_bytes());
            h.resize(h.len() + (extra_len - 4) as usize, b'Z');
        }
        self.put(&h)?;
        debug_assert_eq!(self.pos % ALIGN, 0);
        self.put(data)?;
        self.entries.push((name, crc, size, offset));
        Ok(())
    }

    fn finish(mut self) -> Result<(), WriteError> {
        let count = u16::try_from(self.entries.len())
            .map_err(|_| WriteError::TooManyEntries(self.entries.len()))?;
        let cd_start = Self::u32_field(self.pos, "archive size")?;
        let mut cd = Vec::new();
        for (name, crc, size, offset) in &self.entries {
            cd.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
            cd.extend_from_slice(&20u16.to_le_bytes()); // version made by: 2.0, MS-DOS
            cd.extend_from_slice(&20u16.to_le_bytes()); // version needed
            cd.extend_from_slice(&0u16.to_le_bytes()); // flags
            cd.extend_from_slice(&0u16.to_le_bytes()); // method: stored
            cd.extend_from_slice(&DOS_TIME.to_le_bytes());
            cd.extend_from_slice(&DOS_DATE.to_le_bytes());
            cd.extend_from_slice(&crc.to_le_bytes());
            cd.extend_from_slice(&size.to_le_bytes());
            cd.extend_from_slice(&size.to_le_bytes());
            cd.extend_from_slice(&(name.len() as u16).to_le_bytes());
            cd.extend_from_slice(&0u16.to_le_bytes()); // extra length
            cd.extend_from_slice(&0u16.to_le_bytes()); // comment length
            cd.extend_from_slice(&0u16.to_le_bytes()); // disk number
            cd.extend_from_slice(&0u16.to_le_bytes()); // internal attributes
            cd.extend_from_slice(&0u32.to_le_bytes()); // external attributes
            cd.extend_from_slice(&offset.to_le_bytes());
            cd.extend_from_slice(name.as_bytes());
        }
        self.put(&cd)?;
        let cd_size = Self::u32_field(cd.len() as u64, "central directory size")?;
        Self::u32_field(self.pos, "archive size")?;
        let mut end = Vec::with_capacity(22);
        end.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
        end.extend_from_slice(&0u16.to_le_bytes()); // this disk
        end.extend_from_slice(&0u16.to_le_bytes()); // disk with the central directory
        end.extend_from_slice(&count.to_le_bytes());
        end.extend_from_slice(&count.to_le_bytes());
        end.extend_from_slice(&cd_size.to_le_bytes());
        end.extend_from_slice(&cd_start.to_le_bytes());
        end.extend_from_slice(&0u16.to_le_bytes()); // comment length
        self.put(&end)?;
        self.w.flush().map_err(|e| WriteError::Io(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::pth::parse_pth_bytes;
    use std::io::{Cursor, Read};

    fn sample() -> Vec<(String, Tensor)> {
        let ramp = |n: usize, s: f32| (0..n).map(|i| (i as f32 - 3.5) * s).collect::<Vec<_>>();
        vec![
            (
                "conv.weight".into(),
                Tensor::from_vec(&[2, 3, 2, 2], ramp(24, 0.25)),
            ),
            (
                "bn.running_var".into(),
                Tensor::from_vec(&[2], vec![1.5, f32::MIN_POSITIVE]),
            ),
            ("scalar".into(), Tensor::scalar(-0.0)),
            ("empty".into(), Tensor::from_vec(&[0, 3], vec![])),
            (
                "five_d".into(),
                Tensor::from_vec(&[1, 2, 1, 2, 2], ramp(8, -1.0)),
            ),
            (
                "extremes".into(),
                Tensor::from_vec(&[4], vec![f32::MAX, -f32::INFINITY, 1e-45, f32::NAN]),
            ),
        ]
    }

    #[test]
    fn round_trips_bit_for_bit_through_our_reader() {
        let sd = sample();
        let bytes = pth_to_bytes(&sd).unwrap();
        let back = parse_pth_bytes(&bytes, "mem").unwrap();
        assert_eq!(back.len(), sd.len());
        for ((n, t), (n2, t2)) in sd.iter().zip(&back) {
            assert_eq!(n, n2);
            assert_eq!(t.shape(), t2.shape(), "{n}");
            let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(t), bits(t2), "{n}");
        }
        // Deterministic.
        assert_eq!(bytes, pth_to_bytes(&sd).unwrap());
    }

    #[test]
    fn zip_layout_is_what_torch_writes() {
        let sd = sample();
        let bytes = pth_to_bytes(&sd).unwrap();
        let mut z = zip::ZipArchive::new(Cursor::new(&bytes[..])).unwrap();
        let mut names = vec!["archive/data.pkl".to_string(), "archive/byteorder".into()];
        names.extend((0..sd.len()).map(|i| format!("archive/data/{i}")));
        names.push("archive/version".into());
        assert_eq!(z.len(), names.len());
        for (i, want) in names.iter().enumerate() {
            let mut f = z.by_index(i).unwrap();
            assert_eq!(f.name(), want);
            assert_eq!(f.compression(), zip::CompressionMethod::Stored, "{want}");
            assert_eq!(f.data_start() % ALIGN, 0, "{want} is not 64-byte aligned");
            let mut data = Vec::new();
            f.read_to_end(&mut data).unwrap(); // checks the CRC
            match want.as_str() {
                "archive/byteorder" => assert_eq!(data, b"little"),
                "archive/version" => assert_eq!(data, b"3\n"),
                _ => {}
            }
            if let Some(k) = want.strip_prefix("archive/data/") {
                let t = &sd[k.parse::<usize>().unwrap()].1;
                assert_eq!(data.len(), 4 * t.len(), "{want}");
            }
        }
    }

    #[test]
    fn pickle_matches_torch_save_opcodes() {
        // What torch.save(OrderedDict(a=torch.zeros(2, 3))) writes, up to memo numbering:
        // OrderedDict() MARK 'a' _rebuild_tensor_v2((persid(('storage', FloatStorage, '0',
        // 'cpu', 6)), 0, (2, 3), (3, 1), False, OrderedDict())) SETITEMS STOP.
        let p = state_dict_pickle(&[("a", Tensor::zeros(&[2, 3]))]);
        let mut want: Vec<u8> = vec![0x80, 2, b'c'];
        want.extend(b"collections\nOrderedDict\nq\x00)R(X\x01\x00\x00\x00a");
        want.extend(b"ctorch._utils\n_rebuild_tensor_v2\nq\x01((X\x07\x00\x00\x00storageq\x02");
        want.extend(b"ctorch\nFloatStorage\nq\x03X\x01\x00\x00\x000X\x03\x00\x00\x00cpuq\x04");
        want.extend(b"K\x06tQK\x00K\x02K\x03\x86K\x03K\x01\x86\x89h\x00)Rt");
        want.extend(b"Ru.");
        assert_eq!(p, want);
    }

    #[test]
    fn ints_use_the_smallest_opcode() {
        let enc = |v: usize| {
            let mut p = Pickler {
                out: Vec::new(),
                memo: [false; 5],
            };
            p.int(v);
            p.out
        };
        assert_eq!(enc(255), vec![b'K', 255]);
        assert_eq!(enc(256), vec![b'M', 0, 1]);
        assert_eq!(enc(0x7fff_ffff), vec![b'J', 0xff, 0xff, 0xff, 0x7f]);
        assert_eq!(enc(0x8000_0000), vec![0x8a, 5, 0, 0, 0, 0x80, 0]);
        assert_eq!(enc(1 << 40), vec![0x8a, 6, 0, 0, 0, 0, 0, 1]);
        assert_eq!(contiguous_strides(&[2, 3, 4]), vec![12, 4, 1]);
        assert_eq!(contiguous_strides(&[2, 0, 4]), vec![4, 4, 1]);
        assert_eq!(contiguous_strides(&[]), Vec::<usize>::new());
    }

    #[test]
    fn duplicate_names_are_refused_and_nothing_is_written() {
        let dir = std::env::temp_dir().join(format!("lieposenet-pthw-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("dup.pth");
        let t = Tensor::zeros(&[1]);
        let e = save_pth(&path, &[("x", &t), ("x", &t)])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("dup.pth") && e.contains("`x` appears twice"),
            "{e}"
        );
        assert!(!path.exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
