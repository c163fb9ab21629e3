//! Which folder layout a scene is in, where the scenes under a data root are, and reading a
//! split of any of them.
//!
//! | layout | recognised by | reader |
//! |---|---|---|
//! | 7-Scenes | `TrainSplit.txt` or `TestSplit.txt` | [`super::sevenscenes`] |
//! | Cambridge Landmarks | `dataset_train.txt` or `dataset_test.txt` | [`super::cambridge`] |
//! | COLMAP | `sparse/0/images.txt` or `sparse/0/images.bin` | [`super::colmap`] |
//!
//! A data root is one scene folder or a folder of scene folders (of any layouts). With
//! [`Layout::format`] set, only that layout is recognised.

use std::path::{Path, PathBuf};

use super::error::DataError;
use super::sample::{Sample, Split};
use crate::model::cli_enum::cli_enum;

cli_enum! {
    /// The folder layout of a scene (`--format`).
    pub enum DataFormat {
        SevenScenes = "7scenes",
        Cambridge = "cambridge",
        Colmap = "colmap",
    }
    parse_error = |s| format!("unknown data format {s:?}; expected 7scenes, cambridge or colmap");
}

impl DataFormat {
    /// The layout's name in messages.
    pub fn describe(self) -> &'static str {
        match self {
            DataFormat::SevenScenes => "7-Scenes",
            DataFormat::Cambridge => "Cambridge Landmarks",
            DataFormat::Colmap => "COLMAP",
        }
    }

    /// What a folder of this layout holds, for "no scene here" messages.
    fn marker(self) -> &'static str {
        match self {
            DataFormat::SevenScenes => "TrainSplit.txt or TestSplit.txt",
            DataFormat::Cambridge => "dataset_train.txt or dataset_test.txt",
            DataFormat::Colmap => "sparse/0/images.txt or sparse/0/images.bin",
        }
    }

    /// Whether `dir` is a scene of this layout.
    fn holds(self, dir: &Path) -> bool {
        match self {
            DataFormat::SevenScenes => super::sevenscenes::is_scene_dir(dir),
            DataFormat::Cambridge => super::cambridge::is_scene_dir(dir),
            DataFormat::Colmap => super::colmap::is_scene_dir(dir),
        }
    }
}

/// Every-Nth hold-out of COLMAP scenes without a `test.txt` (the usual one for such scenes).
pub const DEFAULT_TEST_EVERY: usize = 8;

/// How to read a data root: which layout (`None`: detect per scene) and, for COLMAP scenes
/// without `test.txt`, every how many images (by name) one is a test image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    pub format: Option<DataFormat>,
    pub test_every: usize,
}

impl Default for Layout {
    fn default() -> Self {
        Layout {
            format: None,
            test_every: DEFAULT_TEST_EVERY,
        }
    }
}

/// One scene found under a data root.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SceneDir {
    pub name: String,
    pub dir: PathBuf,
    pub format: DataFormat,
}

/// The layout of `dir` if it is a scene; an error if it looks like several and none was chosen.
fn scene_format(dir: &Path, layout: &Layout) -> Result<Option<DataFormat>, DataError> {
    let candidates: Vec<DataFormat> = match layout.format {
        Some(f) => vec![f],
        None => DataFormat::ALL.to_vec(),
    };
    let found: Vec<DataFormat> = candidates.into_iter().filter(|f| f.holds(dir)).collect();
    match found.as_slice() {
        [] => Ok(None),
        [f] => Ok(Some(*f)),
        many => {
            let names: Vec<&str> = many.iter().map(|f| f.describe()).collect();
            Err(DataError::new(
                dir,
                format!(
                    "this folder is a scene of several layouts ({}); choose one with --format",
                    names.join(", ")
                ),
            ))
        }
    }
}

/// The scenes under `root`, sorted by name: `root` itself if it is a scene folder, else every
/// subfolder that is one.
pub fn find_scenes(root: &Path, layout: &Layout) -> Result<Vec<SceneDir>, DataError> {
    if !root.is_dir() {
        let msg = if root.exists() {
            "is not a folder"
        } else {
            "no such folder"
        };
        return Err(DataError::new(root, format!("data root {msg}")));
    }
    if let Some(format) = scene_format(root, layout)? {
        return Ok(vec![SceneDir {
            name: scene_name(root),
            dir: root.to_path_buf(),
            format,
        }]);
    }
    let rd = std::fs::read_dir(root).map_err(|e| DataError::io(root, "cannot list folder", &e))?;
    let mut out = Vec::new();
    for ent in rd {
        let ent = ent.map_err(|e| DataError::io(root, "cannot list folder", &e))?;
        let p = ent.path();
        if !p.is_dir() {
            continue;
        }
        if let Some(format) = scene_format(&p, layout)? {
            out.push(SceneDir {
                name: ent.file_name().to_string_lossy().into_owned(),
                dir: p,
                format,
            });
        }
    }
    if out.is_empty() {
        return Err(DataError::new(root, no_scene_message(root, layout)));
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// "No scene here", naming what each layout needs, and which other layout the folder is in
/// when `--format` chose the wrong one.
fn no_scene_message(root: &Path, layout: &Layout) -> String {
    match layout.format {
        Some(f) => {
            let other = DataFormat::ALL
                .iter()
                .find(|o| **o != f && o.holds(root))
                .map(|o| format!(" (this folder is a {} scene)", o.describe()))
                .unwrap_or_default();
            format!(
                "no {} scene here: neither this folder nor any subfolder holds {}{other}",
                f.describe(),
                f.marker()
            )
        }
        None => {
            let needs: Vec<String> = DataFormat::ALL
                .iter()
                .map(|f| format!("{} ({})", f.marker(), f.describe()))
                .collect();
            format!(
                "no scene here: neither this folder nor any subfolder holds {}",
                needs.join(", or ")
            )
        }
    }
}

fn scene_name(dir: &Path) -> String {
    // `canonicalize` so that `.` still yields the folder's real name.
    let dir = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    dir.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".to_string())
}

/// [`load_split_with`] detecting each scene's layout.
pub fn load_split(root: &Path, scenes: &[String], split: Split) -> Result<Vec<Sample>, DataError> {
    load_split_with(root, scenes, split, &Layout::default())
}

/// Loads every frame of `split` for the chosen scenes. `root` is a scene folder or a folder of
/// scenes; an empty `scenes` means all scenes found. The result is sorted by scene, recording,
/// frame; every pose has been validated and every image file exists.
pub fn load_split_with(
    root: &Path,
    scenes: &[String],
    split: Split,
    layout: &Layout,
) -> Result<Vec<Sample>, DataError> {
    if layout.test_every == 0 {
        return Err(DataError::new(
            root,
            "--test-every must be at least 1 (every Nth image by name is a test image)",
        ));
    }
    let found = find_scenes(root, layout)?;
    let chosen: Vec<SceneDir> = if scenes.is_empty() {
        found
    } else {
        let mut chosen = Vec::new();
        for want in scenes {
            match found.iter().find(|s| &s.name == want) {
                Some(s) => chosen.push(s.clone()),
                None => {
                    let have: Vec<&str> = found.iter().map(|s| s.name.as_str()).collect();
                    return Err(DataError::new(
                        &root.join(want),
                        format!(
                            "scene '{want}' not found (scenes here: {})",
                            have.join(", ")
                        ),
                    ));
                }
            }
        }
        chosen.sort_by(|a, b| a.name.cmp(&b.name));
        chosen.dedup();
        chosen
    };

    let mut samples = Vec::new();
    for s in &chosen {
        samples.extend(match s.format {
            DataFormat::SevenScenes => {
                super::sevenscenes::load_scene_split(&s.dir, &s.name, split)?
            }
            DataFormat::Cambridge => super::cambridge::load_scene_split(&s.dir, &s.name, split)?,
            DataFormat::Colmap => {
                super::colmap::load_scene_split(&s.dir, &s.name, split, layout.test_every)?
            }
        });
    }
    Ok(samples)
}
