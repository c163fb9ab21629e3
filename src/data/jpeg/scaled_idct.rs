//! The box-averaged inverse DCT as a linear map.
//!
//! The mean of the 8-point IDCT over `f` consecutive samples is a fixed combination of the
//! coefficients, so for a block that lands on `n = 8 / f` outputs per axis each output is
//! `Σ_z coef[z] · B[z][out]`, where `B[z]` is the outer product of the averaged 1-D basis
//! functions of coefficient `z` with its quantiser folded in. Adding `coef · B[z]` per nonzero
//! coefficient as the entropy decoder produces it needs no coefficient buffer and no zigzag
//! reordering, and costs one vector multiply-add per coefficient at n ≤ 4.

/// Zigzag position → natural (row-major) index in the 8×8 block.
pub(crate) const ZIGZAG: [usize; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20,
    13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59,
    52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63,
];

/// `m[i][u]`: the mean over output `i`'s `8 / n` samples of the 1-D IDCT basis function `u`,
/// `C(u)/2 · cos((2x + 1)uπ/16)`, `C(0) = 1/√2`, `C(u > 0) = 1`.
fn averaged_basis(n: usize) -> [[f64; 8]; 8] {
    let f = 8 / n;
    let mut m = [[0.0; 8]; 8];
    for (i, row) in m.iter_mut().enumerate().take(n) {
        for (u, v) in row.iter_mut().enumerate() {
            let c = if u == 0 {
                std::f64::consts::FRAC_1_SQRT_2
            } else {
                1.0
            };
            let s: f64 = (i * f..(i + 1) * f)
                .map(|x| (((2 * x + 1) * u) as f64 * std::f64::consts::PI / 16.0).cos())
                .sum();
            *v = c / 2.0 * s / f as f64;
        }
    }
    m
}

/// `B` for one component: 64 rows (zigzag order) of `nx · ny` outputs (row-major), each
/// multiplied by the quantiser of that coefficient.
pub(crate) fn block_table(q: &[u16; 64], nx: usize, ny: usize) -> Vec<f32> {
    let (mx, my) = (averaged_basis(nx), averaged_basis(ny));
    let nn = nx * ny;
    let mut b = vec![0f32; 64 * nn];
    for (z, row) in b.chunks_exact_mut(nn).enumerate() {
        let (v, u) = (ZIGZAG[z] / 8, ZIGZAG[z] % 8);
        for iy in 0..ny {
            for ix in 0..nx {
                row[iy * nx + ix] = (q[z] as f64 * my[iy][v] * mx[ix][u]) as f32;
            }
        }
    }
    b
}

/// A component's output plane at the final resolution (padded to whole blocks).
pub(crate) struct Plane {
    pub data: Vec<u8>,
    pub stride: usize,
    /// Outputs per block across and down.
    pub nx: usize,
    pub ny: usize,
}

impl Plane {
    /// Writes block `(bx, by)`'s outputs, level-shifted by 128, rounded and clamped.
    #[inline(always)]
    pub fn store(&mut self, acc: &[f32], bx: usize, by: usize) {
        let (nx, ny, stride) = (self.nx, self.ny, self.stride);
        let base = by * ny * stride + bx * nx;
        for (r, a) in acc.chunks_exact(nx).take(ny).enumerate() {
            let row = &mut self.data[base + r * stride..base + r * stride + nx];
            for (o, &v) in row.iter_mut().zip(a) {
                // `as` saturates; +128.5 then truncation rounds half up, as libjpeg's descale.
                *o = (v + 128.5).clamp(0.0, 255.0) as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn full_size_basis_is_orthonormal_idct() {
        // n = 8: the plain 1-D IDCT, an orthonormal matrix.
        let m = averaged_basis(8);
        for u in 0..8 {
            for w in 0..8 {
                let dot: f64 = (0..8).map(|x| m[x][u] * m[x][w]).sum();
                let want = if u == w { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-12, "{u} {w} {dot}");
            }
        }
    }

    #[test]
    fn averaging_kills_what_it_should() {
        // One output per block: only the DC survives; two: DC and the odd frequencies.
        let m1 = averaged_basis(1);
        assert!((m1[0][0] - 0.5 * std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-15);
        assert!(m1[0][1..].iter().all(|v| v.abs() < 1e-15));
        let m2 = averaged_basis(2);
        for u in [2, 4, 6] {
            assert!(m2[0][u].abs() < 1e-15 && m2[1][u].abs() < 1e-15);
        }
        assert!(m2[0][1].abs() > 0.1);
    }
}
