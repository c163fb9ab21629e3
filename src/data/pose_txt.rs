//! The 7-Scenes `frame-NNNNNN.pose.txt` format: a 4×4 camera-to-world matrix, 16 whitespace
//! separated numbers (usually four lines of four).
//!
//! The 7-Scenes matrices come from KinectFusion and are printed with about 7 significant digits, so
//! their rotation blocks are only approximately orthonormal. We accept a deviation up to
//! `ORTHONORMAL_TOLERANCE`, then replace the block by the nearest rotation (polar
//! decomposition) before converting it to a quaternion, so every pose that leaves this module is
//! exactly rigid up to f64 rounding.

use std::path::Path;

use super::error::DataError;
use crate::Pose;

/// Largest accepted `max |RᵀR − I|` entry. Printing with 7 digits gives ~1e-7, KinectFusion drift
/// a little more; a matrix scaled by 1 % already gives 0.02, so this still rejects non-rigid input.
pub(crate) const ORTHONORMAL_TOLERANCE: f64 = 1e-2;

/// Tolerance on the bottom row `0 0 0 1`.
pub(crate) const BOTTOM_ROW_TOLERANCE: f64 = 1e-6;

/// Parses the text of a pose file. The error says what is wrong and, where one line is at fault,
/// which (1-based) line.
pub fn parse_pose_text(text: &str) -> Result<Pose, String> {
    parse_inner(text).map_err(|(line, msg)| match line {
        Some(l) => format!("line {l}: {msg}"),
        None => msg,
    })
}

/// Reads and validates one pose file.
pub fn read_pose_file(path: &Path) -> Result<Pose, DataError> {
    let bytes =
        std::fs::read(path).map_err(|e| DataError::io(path, "cannot read pose file", &e))?;
    let text = std::str::from_utf8(&bytes)
        .map_err(|e| DataError::new(path, format!("pose file is not UTF-8 text ({e})")))?;
    parse_inner(text).map_err(|(line, msg)| DataError {
        path: path.to_path_buf(),
        line,
        msg,
    })
}

type ParseErr = (Option<usize>, String);

fn parse_inner(text: &str) -> Result<Pose, ParseErr> {
    // (value, line) for every token, so later checks can point at a line.
    let mut vals: Vec<(f64, usize)> = Vec::with_capacity(16);
    for (i, line) in text.lines().enumerate() {
        let lineno = i + 1;
        for tok in line.split_whitespace() {
            if vals.len() == 16 {
                return Err((
                    Some(lineno),
                    format!(
                        "more than 16 numbers (a 4×4 matrix has 16); extra token '{}'",
                        clip(tok)
                    ),
                ));
            }
            let v: f64 = tok
                .parse()
                .map_err(|_| (Some(lineno), format!("'{}' is not a number", clip(tok))))?;
            if !v.is_finite() {
                return Err((
                    Some(lineno),
                    format!("'{}' is not a finite number", clip(tok)),
                ));
            }
            vals.push((v, lineno));
        }
    }
    if vals.len() != 16 {
        return Err((
            None,
            format!("expected 16 numbers (a 4×4 matrix), found {}", vals.len()),
        ));
    }
    let m = |r: usize, c: usize| vals[r * 4 + c].0;

    let bottom = [m(3, 0), m(3, 1), m(3, 2), m(3, 3)];
    let bad_bottom = bottom[..3].iter().any(|v| v.abs() > BOTTOM_ROW_TOLERANCE)
        || (bottom[3] - 1.0).abs() > BOTTOM_ROW_TOLERANCE;
    if bad_bottom {
        return Err((
            Some(vals[12].1),
            format!(
                "bottom row is [{} {} {} {}], expected [0 0 0 1]",
                bottom[0], bottom[1], bottom[2], bottom[3]
            ),
        ));
    }

    let mut r = [[0.0; 3]; 3];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m(i, j);
        }
    }
    let dev = orthonormality_error(&r);
    // A NaN from overflow in RᵀR must be rejected too.
    if dev.is_nan() || dev > ORTHONORMAL_TOLERANCE {
        return Err((
            None,
            format!(
                "rotation block is not orthonormal: max |RᵀR − I| = {dev:.3e} > {ORTHONORMAL_TOLERANCE:e}"
            ),
        ));
    }
    let d = det3(&r);
    if d <= 0.0 {
        return Err((
            None,
            format!("rotation block has determinant {d:.6} (a reflection, not a rotation)"),
        ));
    }
    let r = nearest_rotation(&r);
    Ok(Pose::from_rt(&r, [m(0, 3), m(1, 3), m(2, 3)]))
}

/// Keeps error messages short when a token is huge garbage.
fn clip(tok: &str) -> String {
    if tok.chars().count() > 24 {
        let s: String = tok.chars().take(24).collect();
        format!("{s}…")
    } else {
        tok.to_string()
    }
}

/// `max_ij |(RᵀR − I)_ij|`.
pub(crate) fn orthonormality_error(r: &[[f64; 3]; 3]) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
            let e = (dot - if i == j { 1.0 } else { 0.0 }).abs();
            // NaN must win so the caller rejects it.
            if e.is_nan() {
                return f64::NAN;
            }
            worst = worst.max(e);
        }
    }
    worst
}

fn det3(r: &[[f64; 3]; 3]) -> f64 {
    r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
}

/// Orthogonal polar factor of a near-rotation by Newton's iteration `X ← (X + X⁻ᵀ)/2`, which
/// converges quadratically for `‖RᵀR − I‖ < 1` and, unlike an SVD, has no failure mode.
pub(crate) fn nearest_rotation(r: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut x = *r;
    for _ in 0..30 {
        let d = det3(&x);
        // Cofactor matrix C satisfies X⁻ᵀ = C / det.
        let c = [
            [
                x[1][1] * x[2][2] - x[1][2] * x[2][1],
                x[1][2] * x[2][0] - x[1][0] * x[2][2],
                x[1][0] * x[2][1] - x[1][1] * x[2][0],
            ],
            [
                x[0][2] * x[2][1] - x[0][1] * x[2][2],
                x[0][0] * x[2][2] - x[0][2] * x[2][0],
                x[0][1] * x[2][0] - x[0][0] * x[2][1],
            ],
            [
                x[0][1] * x[1][2] - x[0][2] * x[1][1],
                x[0][2] * x[1][0] - x[0][0] * x[1][2],
                x[0][0] * x[1][1] - x[0][1] * x[1][0],
            ],
        ];
        let mut change: f64 = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                let nv = 0.5 * (x[i][j] + c[i][j] / d);
                change = change.max((nv - x[i][j]).abs());
                x[i][j] = nv;
            }
        }
        if change < 1e-15 {
            break;
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_seven_scenes_style_text() {
        let txt = "9.9935108e-001\t-1.5060962e-002\t-3.2796362e-002\t6.3051224e-003\t\n\
                   1.4798594e-002\t9.9984384e-001\t-8.1995986e-003\t5.2838922e-002\t\n\
                   3.2914832e-002\t7.7089411e-003\t9.9942839e-001\t-4.6038225e-002\t\n\
                   0.0000000e+000\t0.0000000e+000\t0.0000000e+000\t1.0000000e+000\t\n";
        let p = parse_pose_text(txt).unwrap();
        assert!((p.t[0] - 6.3051224e-3).abs() < 1e-15);
        assert!((p.t[2] + 4.6038225e-2).abs() < 1e-15);
        let n: f64 = p.q.iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-12);
        // The repaired rotation is within the printing error of the input.
        let r = p.rotation();
        assert!((r[0][0] - 0.99935108).abs() < 1e-4);
        assert!((r[1][2] + 8.1995986e-3).abs() < 1e-4);
    }

    #[test]
    fn nearest_rotation_is_orthonormal_and_close() {
        let r = [
            [1.004, 0.003, 0.0],
            [-0.002, 0.997, 0.001],
            [0.0, 0.002, 1.001],
        ];
        let q = nearest_rotation(&r);
        assert!(orthonormality_error(&q) < 1e-14);
        assert!((det3(&q) - 1.0).abs() < 1e-14);
        for i in 0..3 {
            for j in 0..3 {
                assert!((q[i][j] - r[i][j]).abs() < 6e-3);
            }
        }
    }
}
