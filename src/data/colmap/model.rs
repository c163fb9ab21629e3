//! What a COLMAP model holds, as its text and binary readers return it.

use crate::Pose;

/// Largest accepted `| ‖q‖ − 1 |`; COLMAP writes unit quaternions to 17 digits.
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

/// One camera of `cameras.{txt,bin}`.
#[derive(Clone, Debug, PartialEq)]
pub struct Camera {
    pub model: String,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

/// One registered image of `images.{txt,bin}`.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub id: u32,
    pub camera: u32,
    /// Relative to `images/`.
    pub name: String,
    /// Camera-to-world.
    pub pose: Pose,
    /// Where the file defines it: `line N` or `byte N`.
    pub at: String,
}

/// Camera models by COLMAP's id: (name, parameter count).
pub(crate) const CAMERA_MODELS: [(&str, usize); 12] = [
    ("SIMPLE_PINHOLE", 3),
    ("PINHOLE", 4),
    ("SIMPLE_RADIAL", 4),
    ("RADIAL", 5),
    ("OPENCV", 8),
    ("OPENCV_FISHEYE", 8),
    ("FULL_OPENCV", 12),
    ("FOV", 5),
    ("SIMPLE_RADIAL_FISHEYE", 4),
    ("RADIAL_FISHEYE", 5),
    ("THIN_PRISM_FISHEYE", 12),
    ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
];
