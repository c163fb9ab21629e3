//! The Cambridge Landmarks and COLMAP layouts of a rendered scene (the 7-Scenes one is
//! `writer`'s): where frames go, and the pose files that describe them. Poses are written at
//! full precision (Rust's shortest round-trip decimal), so the readers get back exactly the
//! labels the 7-Scenes files give.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::config::SynthConfig;
use crate::data::convention::extrinsics_of;
use crate::data::error::DataError;
use crate::data::layout::DataFormat;
use crate::data::sample::Split;
use crate::Pose;

/// One frame to render: its recording, split, position and pose.
#[derive(Clone, Debug)]
pub(super) struct FrameJob {
    pub seq: u32,
    pub split: Split,
    pub index: usize,
    pub pose: Pose,
    /// The pose the layout's files state: the one the 7-Scenes reader reads back from
    /// [`super::pose_text`] (9 significant digits), so that every layout yields the same poses.
    pub label: Pose,
    /// The image's path relative to the scene folder.
    pub image: PathBuf,
}

/// The folder of recording `seq`'s frames, relative to the scene folder.
pub(super) fn frame_dir(format: DataFormat, seq: u32) -> PathBuf {
    match format {
        DataFormat::SevenScenes => PathBuf::from(format!("seq-{seq:02}")),
        DataFormat::Cambridge => PathBuf::from(format!("seq{seq}")),
        DataFormat::Colmap => Path::new("images").join(format!("seq-{seq:02}")),
    }
}

/// The file name of frame `index` of a recording.
pub(super) fn frame_file(format: DataFormat, index: usize, ext: &str) -> String {
    match format {
        DataFormat::SevenScenes => format!("frame-{index:06}.color.{ext}"),
        DataFormat::Cambridge => format!("frame{index:05}.{ext}"),
        DataFormat::Colmap => format!("frame-{index:06}.{ext}"),
    }
}

fn write(path: &Path, bytes: impl AsRef<[u8]>) -> Result<(), DataError> {
    std::fs::write(path, bytes).map_err(|e| DataError::io(path, "cannot write", &e))
}

/// `/`-separated, as the layouts' files name images on every platform.
fn slash_path(p: &Path) -> String {
    let parts: Vec<String> = p.iter().map(|c| c.to_string_lossy().into_owned()).collect();
    parts.join("/")
}

/// `dataset_train.txt` and `dataset_test.txt`: camera centre and world-to-camera quaternion.
pub(super) fn write_cambridge(out: &Path, jobs: &[FrameJob]) -> Result<(), DataError> {
    for split in [Split::Train, Split::Test] {
        let mut text = String::from(
            "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n",
        );
        for j in jobs.iter().filter(|j| j.split == split) {
            let (q_wc, _) = extrinsics_of(&j.label);
            let c = j.label.t;
            let _ = writeln!(
                text,
                "{} {} {} {} {} {} {} {}",
                slash_path(&j.image),
                c[0],
                c[1],
                c[2],
                q_wc[0],
                q_wc[1],
                q_wc[2],
                q_wc[3]
            );
        }
        write(&out.join(crate::data::cambridge::split_file(split)), text)?;
    }
    Ok(())
}

/// The image's name in the model: its path under `images/`.
fn model_name(j: &FrameJob) -> String {
    slash_path(j.image.strip_prefix("images").unwrap_or(&j.image))
}

/// `sparse/0/{cameras,images,points3D}.{txt,bin}`, `train.txt` and `test.txt`. IMAGE_IDs run
/// against name order (the last image by name is 1), as they do in a real reconstruction whose
/// images were registered in another order than their names'.
pub(super) fn write_colmap(
    out: &Path,
    cfg: &SynthConfig,
    jobs: &[FrameJob],
    binary: bool,
) -> Result<(), DataError> {
    let sparse = crate::data::colmap::sparse_dir(out);
    std::fs::create_dir_all(&sparse)
        .map_err(|e| DataError::io(&sparse, "cannot create folder", &e))?;
    let (fx, fy, cx, cy) = cfg.intrinsics();
    // COLMAP puts the first pixel's centre at (0.5, 0.5), OpenCV at (0, 0).
    let params = [fx, fy, cx + 0.5, cy + 0.5];
    let (w, h) = (cfg.width as u64, cfg.height as u64);
    let n = jobs.len() as u32;
    // (id, job), by id.
    let mut by_id: Vec<(u32, &FrameJob)> = jobs
        .iter()
        .enumerate()
        .map(|(i, j)| (n - i as u32, j))
        .collect();
    by_id.sort_by_key(|(id, _)| *id);
    for stale in ["cameras", "images", "points3D"] {
        for ext in ["txt", "bin"] {
            let _ = std::fs::remove_file(sparse.join(format!("{stale}.{ext}")));
        }
    }
    if binary {
        write_colmap_bin(&sparse, (w, h), &params, &by_id)?;
    } else {
        write_colmap_text(&sparse, (w, h), &params, &by_id)?;
    }
    for split in [Split::Train, Split::Test] {
        let text: String = jobs
            .iter()
            .filter(|j| j.split == split)
            .map(|j| model_name(j) + "\n")
            .collect();
        write(&out.join(format!("{}.txt", split.as_str())), text)?;
    }
    Ok(())
}

fn write_colmap_text(
    sparse: &Path,
    (w, h): (u64, u64),
    p: &[f64; 4],
    by_id: &[(u32, &FrameJob)],
) -> Result<(), DataError> {
    let cameras = format!(
        "# Camera list with one line of data per camera:\n\
         #   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n\
         # Number of cameras: 1\n\
         1 PINHOLE {w} {h} {} {} {} {}\n",
        p[0], p[1], p[2], p[3]
    );
    write(&sparse.join("cameras.txt"), cameras)?;
    let mut images = format!(
        "# Image list with two lines of data per image:\n\
         #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
         #   POINTS2D[] as (X, Y, POINT3D_ID)\n\
         # Number of images: {}, mean observations per image: 0\n",
        by_id.len()
    );
    for (id, j) in by_id {
        let (q, t) = extrinsics_of(&j.label);
        let _ = writeln!(
            images,
            "{id} {} {} {} {} {} {} {} 1 {}\n",
            q[0],
            q[1],
            q[2],
            q[3],
            t[0],
            t[1],
            t[2],
            model_name(j)
        );
    }
    write(&sparse.join("images.txt"), images)?;
    write(
        &sparse.join("points3D.txt"),
        "# 3D point list with one line of data per point:\n\
         #   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n\
         # Number of points: 0, mean track length: 0\n",
    )
}

fn write_colmap_bin(
    sparse: &Path,
    (w, h): (u64, u64),
    p: &[f64; 4],
    by_id: &[(u32, &FrameJob)],
) -> Result<(), DataError> {
    let mut cameras = Vec::new();
    cameras.extend(1u64.to_le_bytes());
    cameras.extend(1u32.to_le_bytes()); // CAMERA_ID
    cameras.extend(1u32.to_le_bytes()); // PINHOLE
    cameras.extend(w.to_le_bytes());
    cameras.extend(h.to_le_bytes());
    for v in p {
        cameras.extend(v.to_le_bytes());
    }
    write(&sparse.join("cameras.bin"), cameras)?;
    let mut images = Vec::new();
    images.extend((by_id.len() as u64).to_le_bytes());
    for (id, j) in by_id {
        let (q, t) = extrinsics_of(&j.label);
        images.extend(id.to_le_bytes());
        for v in q.iter().chain(t.iter()) {
            images.extend(v.to_le_bytes());
        }
        images.extend(1u32.to_le_bytes());
        images.extend(model_name(j).as_bytes());
        images.push(0);
        images.extend(0u64.to_le_bytes());
    }
    write(&sparse.join("images.bin"), images)?;
    write(&sparse.join("points3D.bin"), 0u64.to_le_bytes())
}
