//! Pose conventions of the layouts, turned into ours (camera-to-world, `[w, x, y, z]`, w ≥ 0),
//! and the checks their readers share.

use std::path::{Component, Path, PathBuf};

use crate::Pose;

/// A finite number, or a message naming the token.
pub(crate) fn number(tok: &str) -> Result<f64, String> {
    match tok.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(format!("'{}' is not a finite number", clip(tok))),
        Err(_) => Err(format!("'{}' is not a number", clip(tok))),
    }
}

/// `q` normalised, if its norm is 1 within `tol`.
pub(crate) fn unit_quaternion(q: [f64; 4], tol: f64) -> Result<[f64; 4], String> {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    // False for a NaN norm too.
    let unit = (n - 1.0).abs() <= tol;
    if !unit {
        return Err(format!(
            "quaternion [{} {} {} {}] has norm {n:.6}, not 1 within {tol:e}",
            q[0], q[1], q[2], q[3]
        ));
    }
    Ok(q.map(|v| v / n))
}

/// Camera-to-world pose of a camera whose world-to-camera rotation is the unit quaternion
/// `q_wc` and whose centre is `centre`: the rotation is `q_wc`'s conjugate.
pub(crate) fn camera_to_world_from_centre(q_wc: [f64; 4], centre: [f64; 3]) -> Pose {
    let [w, x, y, z] = q_wc;
    // The conjugate, with the sign that makes w ≥ 0 (q and −q are one rotation).
    let s = if w < 0.0 { -1.0 } else { 1.0 };
    Pose {
        t: centre,
        q: [s * w, -s * x, -s * y, -s * z],
    }
}

/// Camera-to-world pose of the world-to-camera transform `x_cam = R(q_wc)·x_world + t`: the
/// camera centre is `−Rᵀt`.
pub(crate) fn camera_to_world_from_extrinsics(q_wc: [f64; 4], t: [f64; 3]) -> Pose {
    let r = Pose {
        t: [0.0; 3],
        q: q_wc,
    }
    .rotation();
    let centre: [f64; 3] =
        std::array::from_fn(|j| -(r[0][j] * t[0] + r[1][j] * t[1] + r[2][j] * t[2]));
    camera_to_world_from_centre(q_wc, centre)
}

/// The inverse of [`camera_to_world_from_extrinsics`]: `(q_wc, t)` with `t = −R_wc·centre`.
pub(crate) fn extrinsics_of(p: &Pose) -> ([f64; 4], [f64; 3]) {
    let q_wc = [p.q[0], -p.q[1], -p.q[2], -p.q[3]];
    let r = Pose {
        t: [0.0; 3],
        q: q_wc,
    }
    .rotation();
    let t = std::array::from_fn(|i| -(r[i][0] * p.t[0] + r[i][1] * p.t[1] + r[i][2] * p.t[2]));
    (q_wc, t)
}

/// `scene_dir/name` for an image path a pose file names, which must stay inside the folder
/// (relative, no `..`): a split file must not make us read `/etc/passwd` as a frame.
pub(crate) fn relative_image(scene_dir: &Path, name: &str) -> Result<PathBuf, String> {
    let p = Path::new(name);
    let inside = p
        .components()
        .all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if name.is_empty() || !inside {
        return Err(format!(
            "image path '{}' must be relative to the scene folder, without '..'",
            clip(name)
        ));
    }
    Ok(scene_dir.join(p))
}

/// Keeps error messages short when a token is huge garbage.
pub(crate) fn clip(tok: &str) -> String {
    if tok.chars().count() > 40 {
        let s: String = tok.chars().take(40).collect();
        format!("{s}…")
    } else {
        tok.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extrinsics_round_trip() {
        let q = unit_quaternion([0.9, 0.1, -0.3, 0.2], 1.0).unwrap();
        let t = [0.4, -1.5, 2.25];
        let p = camera_to_world_from_extrinsics(q, t);
        // The centre maps to the camera origin: R·c + t = 0.
        let r = Pose { t: [0.0; 3], q }.rotation();
        for i in 0..3 {
            let v: f64 = (0..3).map(|j| r[i][j] * p.t[j]).sum::<f64>() + t[i];
            assert!(v.abs() < 1e-14);
        }
        // The camera-to-world rotation is the transpose of the world-to-camera one.
        let rc = p.rotation();
        for i in 0..3 {
            for j in 0..3 {
                assert!((rc[i][j] - r[j][i]).abs() < 1e-15);
            }
        }
        let (q2, t2) = extrinsics_of(&p);
        for k in 0..3 {
            assert!((t2[k] - t[k]).abs() < 1e-14);
        }
        assert!(q2.iter().zip(q).all(|(a, b)| (a - b).abs() < 1e-15));
    }

    #[test]
    fn image_paths_stay_inside() {
        let d = Path::new("/data/scene");
        assert!(relative_image(d, "seq1/frame00001.png").is_ok());
        assert!(relative_image(d, "../other/x.png").is_err());
        assert!(relative_image(d, "/etc/passwd").is_err());
        assert!(relative_image(d, "").is_err());
    }
}
