//! The colour of every surface of the room: its procedural textures applied.

use super::scene::{Scene, Surface};
use super::texture::{fbm, ffloor, frac, hash01, hsv, lerp3, scale, value_noise};

impl Scene {
    /// Surface colour (albedo) at point `p`.
    pub(super) fn albedo(&self, s: Surface, p: [f64; 3]) -> [f64; 3] {
        let [w, d, _h] = self.room;
        let salt = self.salt;
        match s {
            Surface::North => {
                for poster in &self.posters {
                    if let Some(c) = poster.colour(p[0], p[2]) {
                        return c;
                    }
                }
                // Plaster whose tint drifts from one end to the other, so position along the
                // wall is visible even between posters.
                let n = fbm(p[0] * 3.0, p[2] * 3.0, salt);
                let tint = hsv(self.hue0 + 0.1 + 0.25 * p[0] / w, 0.25, 0.85);
                scale(tint, 0.8 + 0.25 * n)
            }
            Surface::East => {
                let (y0, y1, z0, z1) = self.window;
                if p[1] > y0 && p[1] < y1 && p[2] > z0 && p[2] < z1 {
                    let frame = 0.05;
                    let mid = 0.5 * (y0 + y1);
                    if p[1] < y0 + frame
                        || p[1] > y1 - frame
                        || p[2] < z0 + frame
                        || p[2] > z1 - frame
                        || (p[1] - mid).abs() < 0.02
                    {
                        return [0.92, 0.92, 0.9];
                    }
                    let sky = (p[2] - z0) / (z1 - z0);
                    return lerp3([0.55, 0.75, 0.95], [0.25, 0.45, 0.85], sky);
                }
                // Running-bond bricks; each brick gets its own shade.
                let (bw, bh, mortar) = (0.3, 0.12, 0.015);
                let row = ffloor(p[2] / bh);
                let shift = if (row as i64) % 2 == 0 { 0.0 } else { 0.5 * bw };
                let col = ffloor((p[1] + shift) / bw);
                let (fu, fz) = ((p[1] + shift) / bw - col, p[2] / bh - row);
                if fu * bw < mortar || fz * bh < mortar {
                    return [0.7, 0.68, 0.62];
                }
                let k = hash01(col as i64, row as i64, salt + 11);
                let base = hsv(0.02 + 0.04 * k, 0.65, 0.45 + 0.3 * k);
                scale(base, 0.85 + 0.3 * fbm(p[1] * 20.0, p[2] * 20.0, salt + 12))
            }
            Surface::West => {
                // Plain periodic stripes: deliberately identical every 0.25 m.
                if frac(p[1] / 0.25) < 0.5 {
                    [0.1, 0.45, 0.45]
                } else {
                    [0.88, 0.85, 0.75]
                }
            }
            Surface::South => scale(
                [0.55, 0.65, 0.5],
                0.8 + 0.3 * fbm(p[0] * 2.0, p[2] * 2.0, salt + 3),
            ),
            Surface::Floor => {
                let (tx, ty) = (ffloor(p[0] / 0.5), ffloor(p[1] / 0.5));
                let k = hash01(tx as i64, ty as i64, salt + 21);
                let dark = (tx as i64 + ty as i64) % 2 == 0;
                let base = if dark {
                    hsv(0.07 + 0.03 * k, 0.6, 0.35 + 0.15 * k)
                } else {
                    hsv(0.1 + 0.03 * k, 0.45, 0.65 + 0.2 * k)
                };
                // Grain runs along x.
                let grain = value_noise(p[0] * 3.0, p[1] * 40.0, salt + 22);
                let c = scale(base, 0.85 + 0.3 * grain);
                // A fringe toward the north and east walls, so the floor is not a pure tiling.
                let edge = ((p[1] / d).powi(4) * 0.3).min(0.3);
                lerp3(c, [0.3, 0.1, 0.35], edge * (p[0] / w))
            }
            Surface::Ceiling => {
                let (fx, fy) = (frac(p[0] / 0.6), frac(p[1] / 0.6));
                if fx < 0.04 || fy < 0.04 {
                    [0.6, 0.6, 0.6]
                } else {
                    [0.93, 0.93, 0.9]
                }
            }
            Surface::CylinderSide => {
                // Horizontal bands: the same from every direction around the axis.
                if frac(p[2] / 0.15) < 0.5 {
                    [0.95, 0.45, 0.1]
                } else {
                    [0.95, 0.95, 0.92]
                }
            }
            Surface::CylinderTop => [0.95, 0.45, 0.1],
            Surface::Cabinet(face) => {
                let n = value_noise(p[0] * 4.0 + p[1] * 4.0, p[2] * 30.0, salt + 31);
                let base = if face == 5 {
                    [0.55, 0.4, 0.25]
                } else {
                    [0.32, 0.2, 0.12]
                };
                scale(base, 0.8 + 0.35 * n)
            }
        }
    }
}
