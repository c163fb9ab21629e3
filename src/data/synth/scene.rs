//! The room's geometry, derived from the seed, and ray intersection with it.

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::config::SynthConfig;
use super::paths::mix;
use super::texture::{hsv, Poster};

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Surface {
    Floor,
    Ceiling,
    West,
    East,
    South,
    North,
    CylinderSide,
    CylinderTop,
    Cabinet(usize), // face 0..6: -x,+x,-y,+y,-z,+z
}

/// Scene geometry and texture parameters, derived from the seed.
pub(super) struct Scene {
    pub(super) room: [f64; 3],
    pub(super) cyl: (f64, f64, f64, f64), // centre x, y, radius, height
    pub(super) cab_lo: [f64; 3],
    pub(super) cab_hi: [f64; 3],
    pub(super) posters: Vec<Poster>,
    pub(super) window: (f64, f64, f64, f64), // on the east wall: y0, y1, z0, z1
    pub(super) light: [f64; 3],
    pub(super) salt: u64,
    pub(super) hue0: f64,
    pub(super) intr: (f64, f64, f64, f64),
}

impl Scene {
    pub(super) fn new(cfg: &SynthConfig) -> Scene {
        let [w, d, h] = cfg.room;
        let mut rng = StdRng::seed_from_u64(mix(cfg.seed, 7));
        let hue0: f64 = rng.gen_range(0.0..1.0);
        let slots = 4;
        let posters = (0..slots)
            .map(|k| {
                let slot = w / slots as f64;
                let pw = rng.gen_range(0.45..0.8) * slot;
                let u0 = k as f64 * slot + rng.gen_range(0.05..0.95) * (slot - pw);
                let ph = rng.gen_range(0.4..0.8);
                let z0 = rng.gen_range(0.9..(h - 0.3 - ph).max(0.95));
                // Hues spread round the wheel so each poster is identifiable.
                let hue = hue0 + k as f64 / slots as f64 + rng.gen_range(-0.05..0.05);
                Poster {
                    u0,
                    u1: u0 + pw,
                    z0,
                    z1: z0 + ph,
                    bg: hsv(hue, 0.75, 0.85),
                    fg: hsv(hue + 0.45, 0.6, 0.95),
                    motif: k as u32,
                }
            })
            .collect();
        Scene {
            room: cfg.room,
            cyl: (w - 0.7, d - 0.7, 0.25, 1.1),
            cab_lo: [0.25, d - 0.6, 0.0],
            cab_hi: [1.0, d - 0.05, 0.9],
            posters,
            window: (0.3 * d, 0.65 * d, 1.0, (h - 0.5).max(1.3)),
            light: [w / 2.0, d / 2.0, h - 0.08],
            salt: mix(cfg.seed, 99),
            hue0,
            intr: cfg.intrinsics(),
        }
    }

    /// Nearest hit of the ray `o + t·d` (t > 0): `(t, surface, point, normal)`.
    pub(super) fn intersect(
        &self,
        o: [f64; 3],
        d: [f64; 3],
    ) -> Option<(f64, Surface, [f64; 3], [f64; 3])> {
        let mut best: Option<(f64, Surface, [f64; 3])> = None;
        let take =
            |t: f64, s: Surface, n: [f64; 3], best: &mut Option<(f64, Surface, [f64; 3])>| {
                if t > 1e-9 && best.is_none_or(|b| t < b.0) {
                    *best = Some((t, s, n));
                }
            };
        // Room walls from inside.
        let walls = [
            (Surface::West, Surface::East),
            (Surface::South, Surface::North),
            (Surface::Floor, Surface::Ceiling),
        ];
        for a in 0..3 {
            if d[a] > 0.0 {
                let mut n = [0.0; 3];
                n[a] = -1.0;
                take((self.room[a] - o[a]) / d[a], walls[a].1, n, &mut best);
            } else if d[a] < 0.0 {
                let mut n = [0.0; 3];
                n[a] = 1.0;
                take(-o[a] / d[a], walls[a].0, n, &mut best);
            }
        }
        // Vertical cylinder, side and top cap.
        let (cx, cy, r, ch) = self.cyl;
        let (ox, oy) = (o[0] - cx, o[1] - cy);
        let qa = d[0] * d[0] + d[1] * d[1];
        if qa > 0.0 {
            let qb = 2.0 * (ox * d[0] + oy * d[1]);
            let qc = ox * ox + oy * oy - r * r;
            let disc = qb * qb - 4.0 * qa * qc;
            if disc >= 0.0 {
                let t = (-qb - disc.sqrt()) / (2.0 * qa);
                let z = o[2] + t * d[2];
                if (0.0..=ch).contains(&z) {
                    let px = (ox + t * d[0]) / r;
                    let py = (oy + t * d[1]) / r;
                    take(t, Surface::CylinderSide, [px, py, 0.0], &mut best);
                }
            }
        }
        if d[2] < 0.0 && o[2] > ch {
            let t = (ch - o[2]) / d[2];
            let (px, py) = (ox + t * d[0], oy + t * d[1]);
            if px * px + py * py <= r * r {
                take(t, Surface::CylinderTop, [0.0, 0.0, 1.0], &mut best);
            }
        }
        // Cabinet (axis-aligned box, seen from outside): slab test.
        let (mut t0, mut t1, mut face) = (f64::NEG_INFINITY, f64::INFINITY, 0usize);
        let mut hit = true;
        for a in 0..3 {
            if d[a] == 0.0 {
                if o[a] < self.cab_lo[a] || o[a] > self.cab_hi[a] {
                    hit = false;
                }
                continue;
            }
            let (mut ta, mut tb) = (
                (self.cab_lo[a] - o[a]) / d[a],
                (self.cab_hi[a] - o[a]) / d[a],
            );
            let mut f = 2 * a; // entering through the low face
            if ta > tb {
                std::mem::swap(&mut ta, &mut tb);
                f = 2 * a + 1;
            }
            if ta > t0 {
                t0 = ta;
                face = f;
            }
            t1 = t1.min(tb);
        }
        if hit && t0 <= t1 && t0 > 0.0 {
            let mut n = [0.0; 3];
            n[face / 2] = if face % 2 == 0 { -1.0 } else { 1.0 };
            take(t0, Surface::Cabinet(face), n, &mut best);
        }
        best.map(|(t, s, n)| (t, s, [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]], n))
    }
}
