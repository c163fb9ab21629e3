//! The COLMAP layout: a reconstruction of the frames, as COLMAP's `mapper` writes it.
//!
//! ```text
//! SCENE/images/…                     the frames, any folder structure (PNG or JPEG)
//! SCENE/sparse/0/cameras.{txt,bin}   CAMERA_ID MODEL WIDTH HEIGHT PARAMS…
//! SCENE/sparse/0/images.{txt,bin}    IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, per image
//! SCENE/test.txt, SCENE/train.txt    optional: image names (relative to images/), one a line
//! ```
//!
//! `QW QX QY QZ TX TY TZ` is the world-to-camera transform (`x_cam = R·x_world + t`); the
//! samples' poses are its inverse, camera-to-world, so the translation is the camera centre
//! `−Rᵀt` — in the model's units, which are arbitrary unless the model was aligned to metres.
//! Images are ordered by name, whatever their IMAGE_ID order. The test split is `test.txt`'s
//! images, or without it every Nth image by name (`--test-every`, default 8); the training split
//! is `train.txt`'s, or without it every image not in the test split. When both `.bin` and
//! `.txt` models are present the binary one is read.

mod binary;
mod model;
mod text;

pub use binary::{parse_cameras_bin, parse_images_bin};
pub use model::{Camera, Image, QUATERNION_NORM_TOLERANCE};
pub use text::{parse_cameras_text, parse_images_text};

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use super::error::DataError;
use super::sample::{Sample, Split};

/// The model folder.
pub fn sparse_dir(scene_dir: &Path) -> PathBuf {
    scene_dir.join("sparse").join("0")
}

pub(crate) fn is_scene_dir(dir: &Path) -> bool {
    let s = sparse_dir(dir);
    s.join("images.txt").is_file() || s.join("images.bin").is_file()
}

/// Reads `bytes` of `path` as UTF-8.
fn utf8<'a>(bytes: &'a [u8], path: &Path) -> Result<&'a str, DataError> {
    std::str::from_utf8(bytes)
        .map_err(|e| DataError::new(path, format!("file is not UTF-8 text ({e})")))
}

fn read(path: &Path) -> Result<Vec<u8>, DataError> {
    std::fs::read(path).map_err(|e| DataError::io(path, "cannot read", &e))
}

/// The model's cameras and images (binary if present, else text), checked: unique image ids
/// and names, every image's camera defined.
pub fn read_model(scene_dir: &Path) -> Result<(BTreeMap<u32, Camera>, Vec<Image>), DataError> {
    let s = sparse_dir(scene_dir);
    let (images_path, cameras_path) = if s.join("images.bin").is_file() {
        (s.join("images.bin"), s.join("cameras.bin"))
    } else {
        (s.join("images.txt"), s.join("cameras.txt"))
    };
    if !cameras_path.is_file() {
        return Err(DataError::new(
            &cameras_path,
            format!(
                "camera file not found (needed beside {})",
                images_path.display()
            ),
        ));
    }
    let binary = images_path.extension().is_some_and(|e| e == "bin");
    let (cb, ib) = (read(&cameras_path)?, read(&images_path)?);
    let (cameras, images) = if binary {
        (
            parse_cameras_bin(&cb, &cameras_path)?,
            parse_images_bin(&ib, &images_path)?,
        )
    } else {
        (
            parse_cameras_text(utf8(&cb, &cameras_path)?, &cameras_path)?,
            parse_images_text(utf8(&ib, &images_path)?, &images_path)?,
        )
    };
    check_images(&images, &cameras, &images_path)?;
    Ok((cameras, images))
}

/// Unique ids and names; every camera defined; a non-empty model.
fn check_images(
    images: &[Image],
    cameras: &BTreeMap<u32, Camera>,
    path: &Path,
) -> Result<(), DataError> {
    if images.is_empty() {
        return Err(DataError::new(path, "the model has no registered image"));
    }
    let mut ids: HashMap<u32, &str> = HashMap::new();
    let mut names: HashMap<&str, &str> = HashMap::new();
    for im in images {
        let at = |msg: String| DataError::new(path, format!("{}: {msg}", im.at));
        if let Some(prev) = ids.insert(im.id, &im.at) {
            return Err(at(format!(
                "IMAGE_ID {} is used twice (first at {prev})",
                im.id
            )));
        }
        if let Some(prev) = names.insert(&im.name, &im.at) {
            return Err(at(format!(
                "image {} is named twice (first at {prev})",
                im.name
            )));
        }
        if !cameras.contains_key(&im.camera) {
            return Err(at(format!(
                "CAMERA_ID {} of image {} is not in the camera file",
                im.camera, im.name
            )));
        }
    }
    Ok(())
}

/// Names listed in `path` (`test.txt` / `train.txt`), each one in the model; blank lines and
/// `#` comments skipped.
fn read_list(path: &Path, model: &HashSet<&str>) -> Result<Vec<String>, DataError> {
    let bytes = read(path)?;
    let text = utf8(&bytes, path)?;
    let mut out: Vec<String> = Vec::new();
    let mut seen: HashMap<&str, usize> = HashMap::new();
    for (i, line) in text.lines().enumerate() {
        let name = line.trim();
        if name.is_empty() || name.starts_with('#') {
            continue;
        }
        let name = name.strip_prefix("./").unwrap_or(name);
        if !model.contains(name) {
            return Err(DataError::at_line(
                path,
                i + 1,
                format!("names image {name}, which the model does not hold"),
            ));
        }
        if let Some(first) = seen.insert(name, i + 1) {
            return Err(DataError::at_line(
                path,
                i + 1,
                format!("image {name} is listed twice (first on line {first})"),
            ));
        }
        out.push(name.to_string());
    }
    if out.is_empty() {
        return Err(DataError::new(path, "lists no image"));
    }
    Ok(out)
}

/// Which of `names` (sorted) are in `split`.
fn split_names(
    scene_dir: &Path,
    names: &[&str],
    split: Split,
    test_every: usize,
) -> Result<HashSet<String>, DataError> {
    let model: HashSet<&str> = names.iter().copied().collect();
    let (test_path, train_path) = (scene_dir.join("test.txt"), scene_dir.join("train.txt"));
    let test: HashSet<String> = if test_path.is_file() {
        read_list(&test_path, &model)?.into_iter().collect()
    } else {
        names
            .iter()
            .enumerate()
            .filter(|(i, _)| i % test_every == 0)
            .map(|(_, n)| n.to_string())
            .collect()
    };
    let train: Option<Vec<String>> = if train_path.is_file() {
        Some(read_list(&train_path, &model)?)
    } else {
        None
    };
    if let Some(both) = train.iter().flatten().find(|n| test.contains(*n)) {
        let test_src = if test_path.is_file() {
            test_path.display().to_string()
        } else {
            format!("every {test_every}th image")
        };
        return Err(DataError::new(
            &train_path,
            format!("image {both} is in both the training split and the test split ({test_src})"),
        ));
    }
    Ok(match (split, train) {
        (Split::Test, _) => test,
        (Split::Train, Some(t)) => t.into_iter().collect(),
        (Split::Train, None) => names
            .iter()
            .filter(|n| !test.contains(**n))
            .map(|n| n.to_string())
            .collect(),
    })
}

/// Reads one scene's split, sorted by recording (first folder under `images/`), then name.
pub(crate) fn load_scene_split(
    scene_dir: &Path,
    scene: &str,
    split: Split,
    test_every: usize,
) -> Result<Vec<Sample>, DataError> {
    let (_, mut images) = read_model(scene_dir)?;
    images.sort_by(|a, b| a.name.cmp(&b.name));
    let names: Vec<&str> = images.iter().map(|i| i.name.as_str()).collect();
    let chosen = split_names(scene_dir, &names, split, test_every)?;
    let images_dir = scene_dir.join("images");
    let model_dir = sparse_dir(scene_dir);
    let mut picked: Vec<(&Image, PathBuf)> = Vec::new();
    for im in images.iter().filter(|i| chosen.contains(&i.name)) {
        let file = super::convention::relative_image(&images_dir, &im.name)
            .map_err(|m| DataError::new(&model_dir, format!("{}: {m}", im.at)))?;
        if !file.is_file() {
            return Err(DataError::new(
                &file,
                format!(
                    "image not found (image {} of the model in {})",
                    im.id,
                    model_dir.display()
                ),
            ));
        }
        picked.push((im, file));
    }
    if picked.is_empty() {
        return Err(DataError::new(
            scene_dir,
            format!("the {} split of this COLMAP scene is empty", split.as_str()),
        ));
    }
    let images = picked
        .into_iter()
        .map(|(im, file)| (im.name.clone(), file, im.pose))
        .collect();
    Ok(super::sample::samples_by_name(scene, images))
}
