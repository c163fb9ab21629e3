//! COLMAP's binary model files, `cameras.bin` and `images.bin` (little-endian):
//!
//! ```text
//! cameras.bin  u64 count, then per camera: i32 id, i32 model, u64 width, u64 height,
//!              f64 × (the model's parameter count)
//! images.bin   u64 count, then per image: u32 id, f64 qw qx qy qz tx ty tz, u32 camera id,
//!              the name (bytes up to a NUL), u64 points, (f64 x, f64 y, i64 point id) × points
//! ```
//!
//! Counts come from the file, so nothing is allocated from them before the bytes they promise
//! are known to be there: a 40-byte file claiming 2⁶⁴ images is refused, not trusted.

use std::collections::BTreeMap;
use std::path::Path;

use super::model::{Camera, Image, CAMERA_MODELS, QUATERNION_NORM_TOLERANCE};
use crate::data::convention::{camera_to_world_from_extrinsics, unit_quaternion};
use crate::data::error::DataError;

/// A cursor over a model file whose every read names the file and offset when bytes run out.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    path: &'a Path,
}

impl<'a> Reader<'a> {
    fn err(&self, at: usize, msg: impl std::fmt::Display) -> DataError {
        DataError::new(self.path, format!("byte {at}: {msg}"))
    }

    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], DataError> {
        let left = self.bytes.len() - self.pos;
        if n > left {
            return Err(self.err(
                self.pos,
                format!("file truncated: {what} needs {n} bytes, {left} left"),
            ));
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u64(&mut self, what: &str) -> Result<u64, DataError> {
        Ok(u64::from_le_bytes(
            self.take(8, what)?.try_into().expect("8 bytes"),
        ))
    }

    fn u32(&mut self, what: &str) -> Result<u32, DataError> {
        Ok(u32::from_le_bytes(
            self.take(4, what)?.try_into().expect("4 bytes"),
        ))
    }

    fn f64(&mut self, what: &str) -> Result<f64, DataError> {
        let at = self.pos;
        let v = f64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes"));
        if !v.is_finite() {
            return Err(self.err(at, format!("{what} is {v}, not a finite number")));
        }
        Ok(v)
    }

    /// A count of records of at least `min_size` bytes each, refused if the rest of the file
    /// cannot hold them.
    fn count(&mut self, what: &str, min_size: usize) -> Result<usize, DataError> {
        let at = self.pos;
        let n = self.u64(what)?;
        let left = (self.bytes.len() - self.pos) as u64;
        if n.checked_mul(min_size as u64)
            .is_none_or(|need| need > left)
        {
            return Err(self.err(
                at,
                format!("file truncated or corrupt: {n} {what} need at least {min_size} bytes each, {left} bytes left"),
            ));
        }
        Ok(n as usize)
    }

    fn done(&self) -> Result<(), DataError> {
        if self.pos != self.bytes.len() {
            return Err(self.err(
                self.pos,
                format!(
                    "{} bytes after the last record",
                    self.bytes.len() - self.pos
                ),
            ));
        }
        Ok(())
    }
}

/// `cameras.bin`.
pub fn parse_cameras_bin(bytes: &[u8], path: &Path) -> Result<BTreeMap<u32, Camera>, DataError> {
    let mut r = Reader {
        bytes,
        pos: 0,
        path,
    };
    let n = r.count("cameras", 24)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u32("CAMERA_ID")?;
        let model_id = r.u32("camera model")?;
        let Some(&(model, np)) = CAMERA_MODELS.get(model_id as usize) else {
            return Err(r.err(
                at,
                format!("camera {id}: unknown camera model id {model_id}"),
            ));
        };
        let width = r.u64("width")?;
        let height = r.u64("height")?;
        let params = (0..np)
            .map(|_| r.f64("camera parameter"))
            .collect::<Result<Vec<f64>, _>>()?;
        let cam = Camera {
            model: model.to_string(),
            width,
            height,
            params,
        };
        if out.insert(id, cam).is_some() {
            return Err(r.err(at, format!("CAMERA_ID {id} is defined twice")));
        }
    }
    r.done()?;
    Ok(out)
}

/// `images.bin`.
pub fn parse_images_bin(bytes: &[u8], path: &Path) -> Result<Vec<Image>, DataError> {
    let mut r = Reader {
        bytes,
        pos: 0,
        path,
    };
    // id, pose, camera, an empty name's NUL and the point count: 73 bytes at least.
    let n = r.count("images", 73)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let at = r.pos;
        let id = r.u32("IMAGE_ID")?;
        let mut v = [0.0f64; 7];
        for x in v.iter_mut() {
            *x = r.f64("pose")?;
        }
        let camera = r.u32("CAMERA_ID")?;
        let rest = &r.bytes[r.pos..];
        let Some(len) = rest.iter().position(|&b| b == 0) else {
            return Err(r.err(r.pos, "file truncated: image name without its ending NUL"));
        };
        let name = std::str::from_utf8(&rest[..len])
            .map_err(|_| r.err(r.pos, "image name is not UTF-8"))?
            .to_string();
        if name.is_empty() {
            return Err(r.err(r.pos, format!("image {id} has an empty name")));
        }
        r.pos += len + 1;
        let points = r.count("2-D points", 24)?;
        r.take(points * 24, "2-D points")?;
        let q = unit_quaternion([v[0], v[1], v[2], v[3]], QUATERNION_NORM_TOLERANCE)
            .map_err(|m| r.err(at, format!("image {id}: {m}")))?;
        out.push(Image {
            id,
            camera,
            name,
            pose: camera_to_world_from_extrinsics(q, [v[4], v[5], v[6]]),
            at: format!("byte {at}"),
        });
    }
    r.done()?;
    Ok(out)
}
