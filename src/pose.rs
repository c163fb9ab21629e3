//! The pose type shared by data, losses and metrics.
//!
//! Convention (fixed project-wide): a pose is camera-to-world, translation in metres, rotation as a
//! unit quaternion ordered `[w, x, y, z]` (scalar first) with `w >= 0` after conversion from a
//! matrix. Pose files hold 4×4 matrices, so the quaternion order only matters at our own
//! boundaries (network outputs, JSON from `predict`).

/// A rigid camera-to-world pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Translation (camera centre in world coordinates), metres.
    pub t: [f64; 3],
    /// Unit quaternion `[w, x, y, z]`.
    pub q: [f64; 4],
}

impl Pose {
    pub const IDENTITY: Pose = Pose {
        t: [0.0; 3],
        q: [1.0, 0.0, 0.0, 0.0],
    };

    /// From a row-major 3×3 rotation and a translation. Uses Shepperd's method (pick the largest
    /// of w², x², y², z² as the pivot) so every branch divides by a number ≥ 1/2.
    pub fn from_rt(r: &[[f64; 3]; 3], t: [f64; 3]) -> Pose {
        let tr = r[0][0] + r[1][1] + r[2][2];
        let cand = [tr, r[0][0], r[1][1], r[2][2]];
        let mut k = 0;
        for i in 1..4 {
            if cand[i] > cand[k] {
                k = i;
            }
        }
        let mut q = match k {
            0 => {
                let s = (1.0 + tr).max(0.0).sqrt() * 2.0; // s = 4w
                [
                    0.25 * s,
                    (r[2][1] - r[1][2]) / s,
                    (r[0][2] - r[2][0]) / s,
                    (r[1][0] - r[0][1]) / s,
                ]
            }
            1 => {
                let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).max(0.0).sqrt() * 2.0; // 4x
                [
                    (r[2][1] - r[1][2]) / s,
                    0.25 * s,
                    (r[0][1] + r[1][0]) / s,
                    (r[0][2] + r[2][0]) / s,
                ]
            }
            2 => {
                let s = (1.0 - r[0][0] + r[1][1] - r[2][2]).max(0.0).sqrt() * 2.0; // 4y
                [
                    (r[0][2] - r[2][0]) / s,
                    (r[0][1] + r[1][0]) / s,
                    0.25 * s,
                    (r[1][2] + r[2][1]) / s,
                ]
            }
            _ => {
                let s = (1.0 - r[0][0] - r[1][1] + r[2][2]).max(0.0).sqrt() * 2.0; // 4z
                [
                    (r[1][0] - r[0][1]) / s,
                    (r[0][2] + r[2][0]) / s,
                    (r[1][2] + r[2][1]) / s,
                    0.25 * s,
                ]
            }
        };
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
        for v in q.iter_mut() {
            *v *= sign / n;
        }
        Pose { t, q }
    }

    /// From a row-major 4×4 homogeneous matrix (the 7-Scenes `pose.txt` content).
    pub fn from_matrix(m: &[[f64; 4]; 4]) -> Pose {
        let r = [
            [m[0][0], m[0][1], m[0][2]],
            [m[1][0], m[1][1], m[1][2]],
            [m[2][0], m[2][1], m[2][2]],
        ];
        Pose::from_rt(&r, [m[0][3], m[1][3], m[2][3]])
    }

    /// Row-major rotation matrix of the (assumed unit) quaternion.
    pub fn rotation(&self) -> [[f64; 3]; 3] {
        let [w, x, y, z] = self.q;
        [
            [
                1.0 - 2.0 * (y * y + z * z),
                2.0 * (x * y - w * z),
                2.0 * (x * z + w * y),
            ],
            [
                2.0 * (x * y + w * z),
                1.0 - 2.0 * (x * x + z * z),
                2.0 * (y * z - w * x),
            ],
            [
                2.0 * (x * z - w * y),
                2.0 * (y * z + w * x),
                1.0 - 2.0 * (x * x + y * y),
            ],
        ]
    }

    /// Row-major 4×4 homogeneous matrix.
    pub fn to_matrix(&self) -> [[f64; 4]; 4] {
        let r = self.rotation();
        [
            [r[0][0], r[0][1], r[0][2], self.t[0]],
            [r[1][0], r[1][1], r[1][2], self.t[1]],
            [r[2][0], r[2][1], r[2][2], self.t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrix_round_trip_all_pivots() {
        // One rotation per Shepperd branch: identity-ish, and π-ish turns about x, y, z.
        let qs = [
            [0.9, 0.1, -0.3, 0.2],
            [0.05, 0.99, 0.1, -0.02],
            [0.01, 0.1, 0.98, 0.1],
            [0.02, -0.1, 0.1, 0.97],
        ];
        for q in qs {
            let n = q.iter().map(|v: &f64| v * v).sum::<f64>().sqrt();
            let q = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
            let p = Pose {
                t: [1.0, -2.0, 3.0],
                q,
            };
            let back = Pose::from_matrix(&p.to_matrix());
            for i in 0..4 {
                assert!((back.q[i] - q[i]).abs() < 1e-12, "{back:?} vs {q:?}");
            }
            assert_eq!(back.t, p.t);
        }
    }
}
