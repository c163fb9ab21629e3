//! The Cambridge Landmarks layout (PoseNet's outdoor scenes: King's College, Old Hospital, …):
//!
//! ```text
//! SCENE/dataset_train.txt, SCENE/dataset_test.txt   three header lines, then one image a line:
//!                                                   `seq1/frame00001.png X Y Z W P Q R`
//! SCENE/seq1/frame00001.png                         the frames (PNG or JPEG, by content)
//! ```
//!
//! The poses are in the convention of the VisualSFM (NVM) reconstruction the scenes were made
//! with: `X Y Z` is the camera centre in the world, `W P Q R` the unit quaternion (scalar first)
//! of the world-to-camera rotation. [`Sample::pose`] is camera-to-world: the translation is the
//! centre and the rotation the quaternion's conjugate.

use std::collections::HashMap;
use std::path::Path;

use super::convention::{camera_to_world_from_centre, number, relative_image, unit_quaternion};
use super::error::DataError;
use super::sample::{Sample, Split};
use crate::Pose;

/// Largest accepted `| ‖q‖ − 1 |` of a pose's quaternion; within it, the quaternion is
/// normalised. (The files print 6–8 significant digits.)
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// Header lines before the first image line.
const HEADER_LINES: usize = 3;

/// The split file of `split`.
pub fn split_file(split: Split) -> &'static str {
    match split {
        Split::Train => "dataset_train.txt",
        Split::Test => "dataset_test.txt",
    }
}

pub(crate) fn is_scene_dir(dir: &Path) -> bool {
    dir.join(split_file(Split::Train)).is_file() || dir.join(split_file(Split::Test)).is_file()
}

/// One image line of a split file.
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    /// 1-based line in the file.
    pub line: usize,
    /// The image's path relative to the scene folder, as the file names it.
    pub image: String,
    /// Camera-to-world.
    pub pose: Pose,
}

/// Parses a split file's text (`path` only names it in errors): every image line, in file order.
pub fn parse_split_text(text: &str, path: &Path) -> Result<Vec<Entry>, DataError> {
    let mut entries: Vec<Entry> = Vec::new();
    let mut seen: HashMap<&str, usize> = HashMap::new();
    let mut lines = 0;
    for (i, line) in text.lines().enumerate() {
        lines = i + 1;
        if i < HEADER_LINES || line.trim().is_empty() {
            continue;
        }
        let toks: Vec<&str> = line.split_whitespace().collect();
        if toks.len() != 8 {
            return Err(DataError::at_line(
                path,
                i + 1,
                format!(
                    "expected an image name and 7 numbers (X Y Z W P Q R), found {} fields",
                    toks.len()
                ),
            ));
        }
        let name = toks[0];
        if let Some(first) = seen.insert(name, i + 1) {
            return Err(DataError::at_line(
                path,
                i + 1,
                format!("image {name} is named twice (first on line {first})"),
            ));
        }
        let mut v = [0.0f64; 7];
        for (k, tok) in toks[1..].iter().enumerate() {
            v[k] = number(tok).map_err(|m| DataError::at_line(path, i + 1, m))?;
        }
        let q_wc = unit_quaternion([v[3], v[4], v[5], v[6]], QUATERNION_NORM_TOLERANCE)
            .map_err(|m| DataError::at_line(path, i + 1, m))?;
        entries.push(Entry {
            line: i + 1,
            image: name.to_string(),
            pose: camera_to_world_from_centre(q_wc, [v[0], v[1], v[2]]),
        });
    }
    if lines < HEADER_LINES {
        return Err(DataError::new(
            path,
            format!("expected {HEADER_LINES} header lines before the images, found {lines} lines"),
        ));
    }
    if entries.is_empty() {
        return Err(DataError::new(path, "split file lists no image"));
    }
    Ok(entries)
}

/// Reads one scene's split: every image it lists must exist. Sorted by recording (`seqN`), then
/// image name.
pub(crate) fn load_scene_split(
    scene_dir: &Path,
    scene: &str,
    split: Split,
) -> Result<Vec<Sample>, DataError> {
    let path = scene_dir.join(split_file(split));
    if !path.is_file() {
        return Err(DataError::new(&path, "split file not found"));
    }
    let bytes =
        std::fs::read(&path).map_err(|e| DataError::io(&path, "cannot read split file", &e))?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| DataError::new(&path, format!("split file is not UTF-8 text ({e})")))?;
    let entries = parse_split_text(text, &path)?;
    for e in &entries {
        let image = relative_image(scene_dir, &e.image)
            .map_err(|m| DataError::at_line(&path, e.line, m))?;
        if !image.is_file() {
            return Err(DataError::at_line(
                &path,
                e.line,
                format!("image not found: {}", image.display()),
            ));
        }
    }
    let images = entries
        .into_iter()
        .map(|e| (e.image.clone(), scene_dir.join(&e.image), e.pose))
        .collect();
    Ok(super::sample::samples_by_name(scene, images))
}
