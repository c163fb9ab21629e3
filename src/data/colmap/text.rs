//! COLMAP's text model files, `cameras.txt` and `images.txt`.

use std::collections::BTreeMap;
use std::path::Path;

use super::model::{Camera, Image, CAMERA_MODELS, QUATERNION_NORM_TOLERANCE};
use crate::data::convention::{camera_to_world_from_extrinsics, clip, number, unit_quaternion};
use crate::data::error::DataError;

fn integer<T: std::str::FromStr>(tok: &str, what: &str) -> Result<T, String> {
    tok.parse::<T>()
        .map_err(|_| format!("{what} '{}' is not a valid integer", clip(tok)))
}

/// `cameras.txt`: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS…` a line, `#` comments.
pub fn parse_cameras_text(text: &str, path: &Path) -> Result<BTreeMap<u32, Camera>, DataError> {
    let mut out = BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |m: String| DataError::at_line(path, i + 1, m);
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() < 4 {
            return Err(err(format!(
                "expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS…, found {} fields",
                toks.len()
            )));
        }
        let id: u32 = integer(toks[0], "CAMERA_ID").map_err(err)?;
        let model = toks[1];
        let Some(&(_, n)) = CAMERA_MODELS.iter().find(|(m, _)| *m == model) else {
            return Err(err(format!("unknown camera model '{}'", clip(model))));
        };
        let width: u64 = integer(toks[2], "WIDTH").map_err(err)?;
        let height: u64 = integer(toks[3], "HEIGHT").map_err(err)?;
        if toks.len() != 4 + n {
            return Err(err(format!(
                "a {model} camera has {n} parameters, found {}",
                toks.len() - 4
            )));
        }
        let params = toks[4..]
            .iter()
            .map(|t| number(t))
            .collect::<Result<Vec<f64>, String>>()
            .map_err(err)?;
        let cam = Camera {
            model: model.to_string(),
            width,
            height,
            params,
        };
        if out.insert(id, cam).is_some() {
            return Err(err(format!("CAMERA_ID {id} is defined twice")));
        }
    }
    Ok(out)
}

/// `images.txt`: two lines per image, `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME` and its
/// 2-D points (ignored; an empty line for an image without any), `#` comments.
pub fn parse_images_text(text: &str, path: &Path) -> Result<Vec<Image>, DataError> {
    let mut out = Vec::new();
    // The points line follows each image line and may be empty: only comments are skipped.
    let lines: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim_start().starts_with('#'))
        .collect();
    let blank = |l: &(usize, &str)| l.1.trim().is_empty();
    let mut k = lines.iter().take_while(|l| blank(l)).count();
    while k < lines.len() {
        let (i, line) = lines[k];
        // An image line and its points line; blank lines may end the file.
        k += 2;
        let err = |m: String| DataError::at_line(path, i + 1, m);
        if line.trim().is_empty() {
            if lines[k - 2..].iter().all(blank) {
                break;
            }
            return Err(err("blank line where an image line belongs".to_string()));
        }
        // NAME is the rest of the line: COLMAP writes it last, and it may hold spaces.
        let mut rest = line.trim_start();
        let mut toks = Vec::with_capacity(9);
        while toks.len() < 9 && !rest.is_empty() {
            let end = rest.find(char::is_whitespace).unwrap_or(rest.len());
            toks.push(&rest[..end]);
            rest = rest[end..].trim_start();
        }
        let name = rest.trim_end();
        if toks.len() < 9 || name.is_empty() {
            return Err(err(format!(
                "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, found {} fields",
                toks.len() + usize::from(!name.is_empty())
            )));
        }
        let id: u32 = integer(toks[0], "IMAGE_ID").map_err(err)?;
        let mut v = [0.0f64; 7];
        for (j, t) in toks[1..8].iter().enumerate() {
            v[j] = number(t).map_err(err)?;
        }
        let camera: u32 = integer(toks[8], "CAMERA_ID").map_err(err)?;
        let q =
            unit_quaternion([v[0], v[1], v[2], v[3]], QUATERNION_NORM_TOLERANCE).map_err(err)?;
        out.push(Image {
            id,
            camera,
            name: name.to_string(),
            pose: camera_to_world_from_extrinsics(q, [v[4], v[5], v[6]]),
            at: format!("line {}", i + 1),
        });
    }
    Ok(out)
}
