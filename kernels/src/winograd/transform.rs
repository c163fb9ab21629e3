//! The Winograd transforms of F(2×2,3×3) and F(4×4,3×3) (Lavin & Gray, 2015).
//!
//! A 1-D F(m, 3) computes `m` outputs of a 3-tap correlation from `α = m + 2` inputs:
//! `y = Aᵀ[(G g) ⊙ (Bᵀ d)]`; the 2-D tile nests it: `Y = Aᵀ[(G g Gᵀ) ⊙ (Bᵀ d B)]A`.
//! Interpolation points: F(2,3) uses 0, ±1, ∞; F(4,3) uses 0, ±1, ±2, ∞, the best-conditioned
//! small-integer set for α = 6 (every entry of Bᵀ and Aᵀ is an integer of magnitude ≤ 8, so the
//! data transforms are exact-ish integer combinations and only G carries fractions).
//!
//! The data transforms work on [`V`], a vector of [`LANES`] independent problems (tiles or
//! channels), written as plain per-lane loops that the compiler turns into SIMD; the weight
//! transforms run once per kernel in f64 (their cost is negligible next to the GEMMs).

/// Lanes processed at once by the data transforms.
pub(crate) const LANES: usize = 8;
/// One value per lane.
pub(crate) type V = [f32; LANES];
/// Largest α (F4).
pub(crate) const AMAX: usize = 6;

/// A tile size: its transforms on lane vectors and its G matrix.
pub(crate) trait Kind {
    /// Output tile side.
    const M: usize;
    /// Input tile side, `M + 2`.
    const A: usize;
    /// G (α × 3), the kernel transform.
    const G: [[f64; 3]; AMAX];
    /// `Bᵀ x` (α → α).
    fn bt(x: &[V; AMAX]) -> [V; AMAX];
    /// `Aᵀ x` (α → m; the first `M` outputs are meaningful).
    fn at(x: &[V; AMAX]) -> [V; AMAX];
    /// `A x` (m → α), the adjoint of [`Kind::at`]; the first `M` inputs are read.
    fn a(x: &[V; AMAX]) -> [V; AMAX];
}

pub(crate) struct F2;
pub(crate) struct F4;

impl Kind for F2 {
    const M: usize = 2;
    const A: usize = 4;
    const G: [[f64; 3]; AMAX] = [
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.5, -0.5, 0.5],
        [0.0, 0.0, 1.0],
        [0.0; 3],
        [0.0; 3],
    ];

    #[inline(always)]
    fn bt(x: &[V; AMAX]) -> [V; AMAX] {
        let mut r = [[0.0; LANES]; AMAX];
        for l in 0..LANES {
            let (d0, d1, d2, d3) = (x[0][l], x[1][l], x[2][l], x[3][l]);
            r[0][l] = d0 - d2;
            r[1][l] = d1 + d2;
            r[2][l] = d2 - d1;
            r[3][l] = d1 - d3;
        }
        r
    }

    #[inline(always)]
    fn at(x: &[V; AMAX]) -> [V; AMAX] {
        let mut r = [[0.0; LANES]; AMAX];
        for l in 0..LANES {
            let (m0, m1, m2, m3) = (x[0][l], x[1][l], x[2][l], x[3][l]);
            r[0][l] = m0 + m1 + m2;
            r[1][l] = m1 - m2 - m3;
        }
        r
    }

    #[inline(always)]
    fn a(x: &[V; AMAX]) -> [V; AMAX] {
        let mut r = [[0.0; LANES]; AMAX];
        for l in 0..LANES {
            let (y0, y1) = (x[0][l], x[1][l]);
            r[0][l] = y0;
            r[1][l] = y0 + y1;
            r[2][l] = y0 - y1;
            r[3][l] = -y1;
        }
        r
    }
}

impl Kind for F4 {
    const M: usize = 4;
    const A: usize = 6;
    const G: [[f64; 3]; AMAX] = [
        [1.0 / 4.0, 0.0, 0.0],
        [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
        [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
        [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
        [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
        [0.0, 0.0, 1.0],
    ];

    /// Rows of Bᵀ: [4 0 −5 0 1 0], [0 −4 −4 1 1 0], [0 4 −4 −1 1 0], [0 −2 −1 2 1 0],
    /// [0 2 −1 −2 1 0], [0 4 0 −5 0 1]; pairs of rows share their even/odd halves.
    #[inline(always)]
    fn bt(x: &[V; AMAX]) -> [V; AMAX] {
        let mut r = [[0.0; LANES]; AMAX];
        for l in 0..LANES {
            let (d0, d1, d2, d3, d4, d5) = (x[0][l], x[1][l], x[2][l], x[3][l], x[4][l], x[5][l]);
            let a = d4 - 4.0 * d2;
            let b = d3 - 4.0 * d1;
            let c = d4 - d2;
            let e = 2.0 * (d3 - d1);
            r[0][l] = 4.0 * d0 - 5.0 * d2 + d4;
            r[1][l] = a + b;
            r[2][l] = a - b;
            r[3][l] = c + e;
            r[4][l] = c - e;
            r[5][l] = 4.0 * d1 - 5.0 * d3 + d5;
        }
        r
    }

    /// Rows of Aᵀ: [1 1 1 1 1 0], [0 1 −1 2 −2 0], [0 1 1 4 4 0], [0 1 −1 8 −8 1].
    #[inline(always)]
    fn at(x: &[V; AMAX]) -> [V; AMAX] {
        let mut r = [[0.0; LANES]; AMAX];
        for l in 0..LANES {
            let (m0, m1, m2, m3, m4, m5) = (x[0][l], x[1][l], x[2][l], x[3][l], x[4][l], x[5][l]);
            let s12 = m1 + m2;
            let d12 = m1 - m2;
            let s34 = m3 + m4;
            let d34 = m3 - m4;
            r[0][l] = m0 + s12 + s34;
            r[1][l] = d12 + 2.0 * d34;
            r[2][l] = s12 + 4.0 * s34;
            r[3][l] = d12 + 8.0 * d34 + m5;
        }
        r
    }

    #[inline(always)]
    fn a(x: &[V; AMAX]) -> [V; AMAX] {
        let mut r = [[0.0; LANES]; AMAX];
        for l in 0..LANES {
            let (y0, y1, y2, y3) = (x[0][l], x[1][l], x[2][l], x[3][l]);
            let e = y0 + y2;
            let o = y1 + y3;
            let e4 = y0 + 4.0 * y2;
            let o8 = 2.0 * y1 + 8.0 * y3;
            r[0][l] = y0;
            r[1][l] = e + o;
            r[2][l] = e - o;
            r[3][l] = e4 + o8;
            r[4][l] = e4 - o8;
            r[5][l] = y3;
        }
        r
    }
}

/// `Bᵀ d B` on an α × α tile (`d[i * α + j]`, row i, column j), in place.
#[inline(always)]
pub(crate) fn input_2d<K: Kind>(d: &mut [V; AMAX * AMAX]) {
    let a = K::A;
    let mut col = [[0.0; LANES]; AMAX];
    for j in 0..a {
        for i in 0..a {
            col[i] = d[i * a + j];
        }
        let t = K::bt(&col);
        for i in 0..a {
            d[i * a + j] = t[i];
        }
    }
    for i in 0..a {
        let mut row = [[0.0; LANES]; AMAX];
        row[..a].copy_from_slice(&d[i * a..i * a + a]);
        let t = K::bt(&row);
        d[i * a..i * a + a].copy_from_slice(&t[..a]);
    }
}

/// `Aᵀ m A`: α × α (`m[i * α + j]`) to m × m (`out[r * M + c]`).
#[inline(always)]
pub(crate) fn output_2d<K: Kind>(m: &[V; AMAX * AMAX], out: &mut [V; 16]) {
    let (a, mm) = (K::A, K::M);
    let mut t = [[0.0; LANES]; AMAX * AMAX];
    let mut col = [[0.0; LANES]; AMAX];
    for j in 0..a {
        for i in 0..a {
            col[i] = m[i * a + j];
        }
        let r = K::at(&col);
        for i in 0..mm {
            t[i * a + j] = r[i];
        }
    }
    for i in 0..mm {
        let mut row = [[0.0; LANES]; AMAX];
        row[..a].copy_from_slice(&t[i * a..i * a + a]);
        let r = K::at(&row);
        out[i * mm..i * mm + mm].copy_from_slice(&r[..mm]);
    }
}

/// `A y Aᵀ`, the adjoint of [`output_2d`]: m × m (`y[r * M + c]`) to α × α (`out[i * α + j]`).
#[inline(always)]
pub(crate) fn output_adjoint_2d<K: Kind>(y: &[V; 16], out: &mut [V; AMAX * AMAX]) {
    let (a, mm) = (K::A, K::M);
    let mut t = [[0.0; LANES]; AMAX * 4];
    let mut col = [[0.0; LANES]; AMAX];
    for c in 0..mm {
        for r in 0..mm {
            col[r] = y[r * mm + c];
        }
        let v = K::a(&col);
        for i in 0..a {
            t[i * mm + c] = v[i];
        }
    }
    for i in 0..a {
        let mut row = [[0.0; LANES]; AMAX];
        row[..mm].copy_from_slice(&t[i * mm..i * mm + mm]);
        let v = K::a(&row);
        out[i * a..i * a + a].copy_from_slice(&v[..a]);
    }
}

/// `U = G g Gᵀ` in f64: a 3×3 kernel (`g[ky * 3 + kx]`) to α × α (`u[i * α + j]`).
pub(crate) fn weight_2d<K: Kind>(g: &[f64; 9], u: &mut [f64; AMAX * AMAX]) {
    let a = K::A;
    // t = G g (α × 3)
    let mut t = [[0.0f64; 3]; AMAX];
    for (i, ti) in t.iter_mut().enumerate().take(a) {
        for (c, tc) in ti.iter_mut().enumerate() {
            *tc = (0..3).map(|k| K::G[i][k] * g[k * 3 + c]).sum();
        }
    }
    for i in 0..a {
        for j in 0..a {
            u[i * a + j] = (0..3).map(|k| t[i][k] * K::G[j][k]).sum();
        }
    }
}

/// `dg = Gᵀ dU G` in f64, the adjoint of [`weight_2d`].
pub(crate) fn weight_adjoint_2d<K: Kind>(du: &[f64; AMAX * AMAX], dg: &mut [f64; 9]) {
    let a = K::A;
    // t = Gᵀ dU (3 × α)
    let mut t = [[0.0f64; AMAX]; 3];
    for (k, tk) in t.iter_mut().enumerate() {
        for (j, tj) in tk.iter_mut().enumerate().take(a) {
            *tj = (0..a).map(|i| K::G[i][k] * du[i * a + j]).sum();
        }
    }
    for k in 0..3 {
        for c in 0..3 {
            dg[k * 3 + c] = (0..a).map(|j| t[k][j] * K::G[j][c]).sum();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lanes(v: &[f64]) -> [V; AMAX] {
        let mut x = [[0.0; LANES]; AMAX];
        for (i, &s) in v.iter().enumerate() {
            x[i] = [s as f32; LANES];
        }
        x
    }

    /// 1-D identity: Aᵀ[(G g) ⊙ (Bᵀ d)] is the 3-tap correlation of d with g, on small
    /// integers (exact in f32 up to G's fractions).
    fn check_1d<K: Kind>() {
        let d: Vec<f64> = (0..K::A).map(|i| (i as f64 * 7.0 % 5.0) - 2.0).collect();
        let g = [0.5, -1.25, 2.0];
        let v = K::bt(&lanes(&d));
        let gg: Vec<f64> = (0..K::A)
            .map(|i| (0..3).map(|k| K::G[i][k] * g[k]).sum())
            .collect();
        let prod: Vec<f64> = (0..K::A).map(|i| gg[i] * v[i][0] as f64).collect();
        let y = K::at(&lanes(&prod));
        for o in 0..K::M {
            let want: f64 = (0..3).map(|k| g[k] * d[o + k]).sum();
            assert!(
                (y[o][0] as f64 - want).abs() < 1e-5,
                "{o}: {} vs {want}",
                y[o][0]
            );
        }
    }

    /// ⟨Aᵀ x, y⟩ = ⟨x, A y⟩.
    fn check_adjoint<K: Kind>() {
        let x: Vec<f64> = (0..K::A).map(|i| i as f64 - 1.5).collect();
        let y: Vec<f64> = (0..K::M).map(|i| 2.0 * i as f64 + 0.25).collect();
        let ax = K::at(&lanes(&x));
        let ay = K::a(&lanes(&y));
        let l: f64 = (0..K::M).map(|i| ax[i][0] as f64 * y[i]).sum();
        let r: f64 = (0..K::A).map(|i| x[i] * ay[i][0] as f64).sum();
        assert!((l - r).abs() < 1e-9, "{l} vs {r}");
    }

    #[test]
    fn f2_identities() {
        check_1d::<F2>();
        check_adjoint::<F2>();
    }

    #[test]
    fn f4_identities() {
        check_1d::<F4>();
        check_adjoint::<F4>();
    }

    #[test]
    fn weight_adjoint() {
        let g: [f64; 9] = std::array::from_fn(|i| i as f64 * 0.3 - 1.0);
        let du: [f64; 36] = std::array::from_fn(|i| (i as f64 * 0.7).sin());
        let (mut u, mut dg) = ([0.0; 36], [0.0; 9]);
        weight_2d::<F4>(&g, &mut u);
        weight_adjoint_2d::<F4>(&du, &mut dg);
        let l: f64 = u.iter().zip(&du).map(|(a, b)| a * b).sum();
        let r: f64 = g.iter().zip(&dg).map(|(a, b)| a * b).sum();
        assert!((l - r).abs() < 1e-12);
    }
}
