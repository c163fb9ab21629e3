//! Shading and ray casting one view of the scene.

use super::config::SynthConfig;
use super::scene::{Scene, Surface};
use super::texture::scale;
use crate::Pose;

impl Scene {
    fn shade(&self, s: Surface, p: [f64; 3], n: [f64; 3]) -> [f64; 3] {
        let a = self.albedo(s, p);
        let l = [
            self.light[0] - p[0],
            self.light[1] - p[1],
            self.light[2] - p[2],
        ];
        let dist2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2];
        let ndotl = ((n[0] * l[0] + n[1] * l[1] + n[2] * l[2]) / dist2.sqrt()).max(0.0);
        let k = 0.4 + 0.9 * ndotl / (1.0 + 0.12 * dist2);
        scale(a, k)
    }

    /// Renders one view: RGB8 (row-major HWC) and z-depth in millimetres.
    pub(super) fn render(&self, pose: &Pose, w: usize, h: usize, ss: usize) -> (Vec<u8>, Vec<u16>) {
        let r = pose.rotation();
        let (fx, fy, cx, cy) = self.intr;
        let o = pose.t;
        let dir = |u: f64, v: f64| {
            let c = [(u - cx) / fx, (v - cy) / fy, 1.0];
            [
                r[0][0] * c[0] + r[0][1] * c[1] + r[0][2] * c[2],
                r[1][0] * c[0] + r[1][1] * c[1] + r[1][2] * c[2],
                r[2][0] * c[0] + r[2][1] * c[1] + r[2][2] * c[2],
            ]
        };
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0u16; w * h];
        let inv = 1.0 / (ss * ss) as f64;
        for y in 0..h {
            for x in 0..w {
                let mut acc = [0.0; 3];
                let mut centre_t = None;
                for sy in 0..ss {
                    for sx in 0..ss {
                        let u = x as f64 - 0.5 + (sx as f64 + 0.5) / ss as f64;
                        let v = y as f64 - 0.5 + (sy as f64 + 0.5) / ss as f64;
                        if let Some((t, s, p, n)) = self.intersect(o, dir(u, v)) {
                            let c = self.shade(s, p, n);
                            for k in 0..3 {
                                acc[k] += c[k];
                            }
                            if 2 * sx + 1 == ss && 2 * sy + 1 == ss {
                                centre_t = Some(t);
                            }
                        }
                    }
                }
                for k in 0..3 {
                    rgb[(y * w + x) * 3 + k] =
                        (acc[k] * inv * 255.0).round().clamp(0.0, 255.0) as u8;
                }
                // Depth of the pixel-centre ray (a sub-sample when `ss` is odd). The direction's
                // camera-frame z component is 1, so the ray parameter t is the z-depth.
                let t =
                    centre_t.or_else(|| self.intersect(o, dir(x as f64, y as f64)).map(|h| h.0));
                depth[y * w + x] = match t {
                    Some(t) => (t * 1000.0).round().clamp(0.0, 65534.0) as u16,
                    None => 65535,
                };
            }
        }
        (rgb, depth)
    }
}

/// Renders one view of the scene that `cfg` describes, without writing files: RGB8 (HWC) and
/// z-depth in millimetres.
pub fn render_view(cfg: &SynthConfig, pose: &Pose) -> (Vec<u8>, Vec<u16>) {
    Scene::new(cfg).render(pose, cfg.width, cfg.height, cfg.supersample)
}
