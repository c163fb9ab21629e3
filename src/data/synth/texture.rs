//! Procedural textures: hashes, value noise, colours, posters, and each surface's albedo.

/// `x.floor()` without a libm call (the baseline x86-64 target has no rounding instruction, and
/// floors dominate texture lookups). Exact for |x| < 2⁶³.
#[inline]
pub(super) fn ffloor(x: f64) -> f64 {
    let i = x as i64 as f64;
    if i > x {
        i - 1.0
    } else {
        i
    }
}

/// Fractional part in [0, 1), like `x.rem_euclid(1.0)`.
#[inline]
pub(super) fn frac(x: f64) -> f64 {
    x - ffloor(x)
}

/// One multiply-xorshift round: plenty for texture noise, and ~10× cheaper than two `mix`es
/// (texture lookups dominate the render time).
#[inline]
fn hash3(x: i64, y: i64, z: u64) -> u64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ z;
    h ^= h >> 32;
    h = h.wrapping_mul(0xD6E8_FEB8_6659_FD93);
    h ^ (h >> 29)
}

pub(super) fn hash01(x: i64, y: i64, z: u64) -> f64 {
    (hash3(x, y, z) >> 11) as f64 / (1u64 << 53) as f64
}

/// Value noise in [0, 1] on a unit lattice, smoothstep-interpolated.
pub(super) fn value_noise(u: f64, v: f64, salt: u64) -> f64 {
    let (iu, iv) = (ffloor(u), ffloor(v));
    let (fu, fv) = (u - iu, v - iv);
    let (iu, iv) = (iu as i64, iv as i64);
    let su = fu * fu * (3.0 - 2.0 * fu);
    let sv = fv * fv * (3.0 - 2.0 * fv);
    let a = hash01(iu, iv, salt);
    let b = hash01(iu + 1, iv, salt);
    let c = hash01(iu, iv + 1, salt);
    let d = hash01(iu + 1, iv + 1, salt);
    let top = a + (b - a) * su;
    let bot = c + (d - c) * su;
    top + (bot - top) * sv
}

/// Three octaves of value noise, in [0, 1].
pub(super) fn fbm(u: f64, v: f64, salt: u64) -> f64 {
    value_noise(u, v, salt) * 0.57
        + value_noise(2.03 * u, 2.03 * v, salt + 1) * 0.29
        + value_noise(4.1 * u, 4.1 * v, salt + 2) * 0.14
}

pub(super) fn hsv(h: f64, s: f64, v: f64) -> [f64; 3] {
    let h6 = frac(h) * 6.0;
    let i = ffloor(h6);
    let f = h6 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as i32 {
        0 | 6 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

#[inline]
pub(super) fn scale(c: [f64; 3], k: f64) -> [f64; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

pub(super) fn lerp3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// A rectangle on a wall, in that wall's (u, z) coordinates, with two colours and a motif.
#[derive(Clone, Debug)]
pub(super) struct Poster {
    pub(super) u0: f64,
    pub(super) u1: f64,
    pub(super) z0: f64,
    pub(super) z1: f64,
    pub(super) bg: [f64; 3],
    pub(super) fg: [f64; 3],
    pub(super) motif: u32,
}

impl Poster {
    pub(super) fn colour(&self, u: f64, z: f64) -> Option<[f64; 3]> {
        if u < self.u0 || u > self.u1 || z < self.z0 || z > self.z1 {
            return None;
        }
        let frame = 0.03;
        if u < self.u0 + frame || u > self.u1 - frame || z < self.z0 + frame || z > self.z1 - frame
        {
            return Some([0.12, 0.1, 0.08]);
        }
        let (w, h) = (self.u1 - self.u0, self.z1 - self.z0);
        let (a, b) = ((u - self.u0) / w, (z - self.z0) / h);
        let inside = match self.motif {
            0 => (a - 0.5).powi(2) + (b - 0.55).powi(2) < 0.09, // disc
            1 => (a + b * 0.7).fract() < 0.35,                  // diagonal bands
            2 => a > 0.2 && a < 0.8 && b > 0.15 && b < 0.45,    // block
            _ => (a - 0.5).abs() + (b - 0.5).abs() < 0.3,       // diamond
        };
        Some(if inside { self.fg } else { self.bg })
    }
}
