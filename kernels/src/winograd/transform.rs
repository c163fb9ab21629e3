//! The Winograd transforms of F(2,3), F(3,3) and F(4,3) (Lavin & Gray, 2015) and the 2-D tiles
//! nested from them, square (F(2×2,3×3), F(4×4,3×3)) or not (F(2×3,3×3), F(4×3,3×3)).
//!
//! A 1-D F(m, 3) computes `m` outputs of a 3-tap correlation from `α = m + 2` inputs:
//! `y = Aᵀ[(G g) ⊙ (Bᵀ d)]`; a 2-D tile nests one along rows and one along columns:
//! `Y = A_rᵀ[(G_r g G_cᵀ) ⊙ (B_rᵀ d B_c)]A_c`.
//! Interpolation points: F(2,3) uses 0, ±1, ∞; F(3,3) 0, ±1, 2, ∞; F(4,3) 0, ±1, ±2, ∞, the
//! best-conditioned small-integer set for α = 6 (every entry of Bᵀ and Aᵀ is an integer of
//! magnitude ≤ 8, so the data transforms are exact-ish integer combinations and only G carries
//! fractions). F(3,3) exists for planes 3 wide (ResNet34's layer 4 at 64×85 is 2×3, layer 3 is
//! 4×6): a square tile would compute a third more outputs than the plane has.
//!
//! All transforms work on [`V`], a vector of [`LANES`] independent problems (tiles, channels
//! or kernels), passed by value so that LLVM keeps them in vector registers; the 2-D transforms
//! apply a 1-D one along rows, then along columns. Everything is f32 without FMA contraction,
//! so every instruction set gives the same bits.

/// Lanes processed at once by the data transforms.
pub(crate) const LANES: usize = 8;
/// One value per lane. Transforms pass whole `V`s by value (never single lanes through
/// memory), which LLVM keeps in vector registers.
pub(crate) type V = [f32; LANES];
/// Largest α (F4).
pub(crate) const AMAX: usize = 6;
/// The zero vector.
pub(crate) const Z: V = [0.0; LANES];

/// What the 1-D transforms combine: one lane vector, or a whole tile row of them (the column
/// pass of a 2-D transform combines rows, element by element, so it needs no transpose).
pub(crate) trait Lin: Copy {
    const ZERO: Self;
    fn add(self, o: Self) -> Self;
    fn sub(self, o: Self) -> Self;
    fn scale(self, k: f32) -> Self;
    fn neg(self) -> Self;
}

impl Lin for V {
    const ZERO: V = Z;
    #[inline(always)]
    fn add(self, o: V) -> V {
        std::array::from_fn(|l| self[l] + o[l])
    }
    #[inline(always)]
    fn sub(self, o: V) -> V {
        std::array::from_fn(|l| self[l] - o[l])
    }
    #[inline(always)]
    fn scale(self, k: f32) -> V {
        std::array::from_fn(|l| k * self[l])
    }
    #[inline(always)]
    fn neg(self) -> V {
        std::array::from_fn(|l| -self[l])
    }
}

/// A tile row: `AMAX` lane vectors.
pub(crate) type Row = [V; AMAX];

/// A tile row of any element (lane arrays, or the AVX registers of `simd`).
impl<E: Lin> Lin for [E; AMAX] {
    const ZERO: [E; AMAX] = [E::ZERO; AMAX];
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        std::array::from_fn(|j| self[j].add(o[j]))
    }
    #[inline(always)]
    fn sub(self, o: Self) -> Self {
        std::array::from_fn(|j| self[j].sub(o[j]))
    }
    #[inline(always)]
    fn scale(self, k: f32) -> Self {
        std::array::from_fn(|j| self[j].scale(k))
    }
    #[inline(always)]
    fn neg(self) -> Self {
        std::array::from_fn(|j| self[j].neg())
    }
}

#[inline(always)]
fn add<E: Lin>(a: E, b: E) -> E {
    a.add(b)
}

#[inline(always)]
fn sub<E: Lin>(a: E, b: E) -> E {
    a.sub(b)
}

#[inline(always)]
fn mul<E: Lin>(k: f32, a: E) -> E {
    a.scale(k)
}

#[inline(always)]
fn neg<E: Lin>(a: E) -> E {
    a.neg()
}

/// A tile size: its 1-D transforms on lane vectors. Arrays are `AMAX` long; only the first
/// `A` (or `M`, or 3) entries are meaningful.
pub(crate) trait Kind {
    /// Output tile side.
    const M: usize;
    /// Input tile side, `M + 2`.
    const A: usize;
    /// `Bᵀ x` (α → α).
    fn bt<E: Lin>(x: [E; AMAX]) -> [E; AMAX];
    /// `Aᵀ x` (α → m).
    fn at<E: Lin>(x: [E; AMAX]) -> [E; AMAX];
    /// `A x` (m → α), the adjoint of [`Kind::at`].
    fn a<E: Lin>(x: [E; AMAX]) -> [E; AMAX];
    /// `G x` (3 → α), the kernel transform.
    fn g<E: Lin>(x: [E; AMAX]) -> [E; AMAX];
    /// `Gᵀ x` (α → 3), its adjoint.
    fn gt<E: Lin>(x: [E; AMAX]) -> [E; AMAX];
}

pub(crate) struct F2;
pub(crate) struct F3;
pub(crate) struct F4;

impl Kind for F2 {
    const M: usize = 2;
    const A: usize = 4;

    /// Rows of Bᵀ: [1 0 −1 0], [0 1 1 0], [0 −1 1 0], [0 1 0 −1].
    #[inline(always)]
    fn bt<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [d0, d1, d2, d3, _, _] = x;
        [
            sub(d0, d2),
            add(d1, d2),
            sub(d2, d1),
            sub(d1, d3),
            E::ZERO,
            E::ZERO,
        ]
    }

    /// Rows of Aᵀ: [1 1 1 0], [0 1 −1 −1].
    #[inline(always)]
    fn at<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [m0, m1, m2, m3, _, _] = x;
        [
            add(add(m0, m1), m2),
            sub(sub(m1, m2), m3),
            E::ZERO,
            E::ZERO,
            E::ZERO,
            E::ZERO,
        ]
    }

    #[inline(always)]
    fn a<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [y0, y1, ..] = x;
        [y0, add(y0, y1), sub(y0, y1), neg(y1), E::ZERO, E::ZERO]
    }

    /// Rows of G: [1 0 0], [½ ½ ½], [½ −½ ½], [0 0 1].
    #[inline(always)]
    fn g<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [g0, g1, g2, ..] = x;
        let e = mul(0.5, add(g0, g2));
        let o = mul(0.5, g1);
        [g0, add(e, o), sub(e, o), g2, E::ZERO, E::ZERO]
    }

    #[inline(always)]
    fn gt<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [u0, u1, u2, u3, _, _] = x;
        let s = mul(0.5, add(u1, u2));
        let d = mul(0.5, sub(u1, u2));
        [add(u0, s), d, add(s, u3), E::ZERO, E::ZERO, E::ZERO]
    }
}

impl Kind for F3 {
    const M: usize = 3;
    const A: usize = 5;

    /// Rows of Bᵀ: [2 −1 −2 1 0], [0 −2 −1 1 0], [0 2 −3 1 0], [0 −1 0 1 0], [0 2 −1 −2 1].
    #[inline(always)]
    fn bt<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [d0, d1, d2, d3, d4, _] = x;
        let s = sub(d3, d1);
        [
            add(sub(mul(2.0, d0), d1), sub(d3, mul(2.0, d2))),
            sub(s, add(d1, d2)),
            add(sub(mul(2.0, d1), mul(3.0, d2)), d3),
            s,
            add(sub(mul(2.0, d1), d2), sub(d4, mul(2.0, d3))),
            E::ZERO,
        ]
    }

    /// Rows of Aᵀ: [1 1 1 1 0], [0 1 −1 2 0], [0 1 1 4 1].
    #[inline(always)]
    fn at<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [m0, m1, m2, m3, m4, _] = x;
        let s12 = add(m1, m2);
        [
            add(add(m0, s12), m3),
            add(sub(m1, m2), mul(2.0, m3)),
            add(add(s12, mul(4.0, m3)), m4),
            E::ZERO,
            E::ZERO,
            E::ZERO,
        ]
    }

    #[inline(always)]
    fn a<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [y0, y1, y2, ..] = x;
        let e = add(y0, y2);
        [
            y0,
            add(e, y1),
            sub(e, y1),
            add(add(y0, mul(2.0, y1)), mul(4.0, y2)),
            y2,
            E::ZERO,
        ]
    }

    /// Rows of G: [½ 0 0], [−½ −½ −½], [−⅙ ⅙ −⅙], [⅙ ⅓ ⅔], [0 0 1].
    #[inline(always)]
    fn g<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [g0, g1, g2, ..] = x;
        [
            mul(0.5, g0),
            mul(-0.5, add(add(g0, g1), g2)),
            mul(-1.0 / 6.0, add(sub(g0, g1), g2)),
            add(
                add(mul(1.0 / 6.0, g0), mul(1.0 / 3.0, g1)),
                mul(2.0 / 3.0, g2),
            ),
            g2,
            E::ZERO,
        ]
    }

    #[inline(always)]
    fn gt<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [u0, u1, u2, u3, u4, _] = x;
        let h1 = mul(-0.5, u1);
        let s2 = mul(1.0 / 6.0, u2);
        [
            add(add(mul(0.5, u0), h1), sub(mul(1.0 / 6.0, u3), s2)),
            add(add(h1, s2), mul(1.0 / 3.0, u3)),
            add(sub(h1, s2), add(mul(2.0 / 3.0, u3), u4)),
            E::ZERO,
            E::ZERO,
            E::ZERO,
        ]
    }
}

impl Kind for F4 {
    const M: usize = 4;
    const A: usize = 6;

    /// Rows of Bᵀ: [4 0 −5 0 1 0], [0 −4 −4 1 1 0], [0 4 −4 −1 1 0], [0 −2 −1 2 1 0],
    /// [0 2 −1 −2 1 0], [0 4 0 −5 0 1]; pairs of rows share their even/odd halves.
    #[inline(always)]
    fn bt<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [d0, d1, d2, d3, d4, d5] = x;
        let a = sub(d4, mul(4.0, d2));
        let b = sub(d3, mul(4.0, d1));
        let c = sub(d4, d2);
        let e = mul(2.0, sub(d3, d1));
        [
            add(sub(mul(4.0, d0), mul(5.0, d2)), d4),
            add(a, b),
            sub(a, b),
            add(c, e),
            sub(c, e),
            add(sub(mul(4.0, d1), mul(5.0, d3)), d5),
        ]
    }

    /// Rows of Aᵀ: [1 1 1 1 1 0], [0 1 −1 2 −2 0], [0 1 1 4 4 0], [0 1 −1 8 −8 1].
    #[inline(always)]
    fn at<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [m0, m1, m2, m3, m4, m5] = x;
        let s12 = add(m1, m2);
        let d12 = sub(m1, m2);
        let s34 = add(m3, m4);
        let d34 = sub(m3, m4);
        [
            add(add(m0, s12), s34),
            add(d12, mul(2.0, d34)),
            add(s12, mul(4.0, s34)),
            add(add(d12, mul(8.0, d34)), m5),
            E::ZERO,
            E::ZERO,
        ]
    }

    #[inline(always)]
    fn a<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [y0, y1, y2, y3, _, _] = x;
        let e = add(y0, y2);
        let o = add(y1, y3);
        let e4 = add(y0, mul(4.0, y2));
        let o8 = add(mul(2.0, y1), mul(8.0, y3));
        [y0, add(e, o), sub(e, o), add(e4, o8), sub(e4, o8), y3]
    }

    /// Rows of G: [¼ 0 0], [−⅙ −⅙ −⅙], [−⅙ ⅙ −⅙], [1/24 1/12 ⅙], [1/24 −1/12 ⅙], [0 0 1].
    #[inline(always)]
    fn g<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [g0, g1, g2, ..] = x;
        let e6 = mul(-1.0 / 6.0, add(g0, g2));
        let o6 = mul(-1.0 / 6.0, g1);
        let e24 = add(mul(1.0 / 24.0, g0), mul(1.0 / 6.0, g2));
        let o12 = mul(1.0 / 12.0, g1);
        [
            mul(0.25, g0),
            add(e6, o6),
            sub(e6, o6),
            add(e24, o12),
            sub(e24, o12),
            g2,
        ]
    }

    #[inline(always)]
    fn gt<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
        let [u0, u1, u2, u3, u4, u5] = x;
        let s12 = add(u1, u2);
        let d12 = sub(u1, u2);
        let s34 = add(u3, u4);
        let d34 = sub(u3, u4);
        [
            add(
                add(mul(0.25, u0), mul(-1.0 / 6.0, s12)),
                mul(1.0 / 24.0, s34),
            ),
            add(mul(-1.0 / 6.0, d12), mul(1.0 / 12.0, d34)),
            add(add(mul(-1.0 / 6.0, s12), mul(1.0 / 6.0, s34)), u5),
            E::ZERO,
            E::ZERO,
            E::ZERO,
        ]
    }
}

/// One 1-D transform, for any [`Lin`] element.
pub(crate) trait Op {
    fn apply<E: Lin>(x: [E; AMAX]) -> [E; AMAX];
}

macro_rules! op {
    ($name:ident, $f:ident) => {
        pub(crate) struct $name<K>(std::marker::PhantomData<K>);
        impl<K: Kind> Op for $name<K> {
            #[inline(always)]
            fn apply<E: Lin>(x: [E; AMAX]) -> [E; AMAX] {
                K::$f(x)
            }
        }
    };
}
op!(Bt, bt);
op!(At, at);
op!(Aa, a);
op!(Gg, g);
op!(Gt, gt);

/// A 2-D tile: `R` along the rows of the plane (index i, height), `C` along its columns
/// (index j, width). Tiles are `AH × AW` inputs and `MH × MW` outputs.
pub(crate) trait Shape {
    type R: Kind;
    type C: Kind;
    const MH: usize = Self::R::M;
    const MW: usize = Self::C::M;
    const AH: usize = Self::R::A;
    const AW: usize = Self::C::A;
    /// Transformed values per tile (one GEMM each).
    const T: usize = Self::AH * Self::AW;
}

/// The tile nesting `R` (rows) and `C` (columns).
pub(crate) struct Tile2<R, C>(std::marker::PhantomData<(R, C)>);

impl<R: Kind, C: Kind> Shape for Tile2<R, C> {
    type R = R;
    type C = C;
}

/// Applies `Fc` along j within each of the first `n_in` rows of `x[i][j]`, then `Fr` along i,
/// combining whole rows. Each output entry is the same expression of the same row results as
/// a column-by-column pass, so the bits are those of transposing, transforming and
/// transposing back, with no data movement.
#[inline(always)]
fn two_d<Fc: Op, Fr: Op>(x: [[V; AMAX]; AMAX], n_in: usize) -> [[V; AMAX]; AMAX] {
    let mut t = [[Z; AMAX]; AMAX];
    for i in 0..n_in {
        t[i] = Fc::apply(x[i]);
    }
    Fr::apply::<Row>(t)
}

/// `B_rᵀ d B_c` on an αh × αw tile `d[i][j]` (row i, column j).
#[inline(always)]
pub(crate) fn input_2d<K: Shape>(d: [[V; AMAX]; AMAX]) -> [[V; AMAX]; AMAX] {
    two_d::<Bt<K::C>, Bt<K::R>>(d, K::AH)
}

/// `A_rᵀ m A_c`: αh × αw to mh × mw.
#[inline(always)]
pub(crate) fn output_2d<K: Shape>(m: [[V; AMAX]; AMAX]) -> [[V; AMAX]; AMAX] {
    two_d::<At<K::C>, At<K::R>>(m, K::AH)
}

/// `A_r y A_cᵀ`, the adjoint of [`output_2d`]: mh × mw to αh × αw.
#[inline(always)]
pub(crate) fn output_adjoint_2d<K: Shape>(y: [[V; AMAX]; AMAX]) -> [[V; AMAX]; AMAX] {
    two_d::<Aa<K::C>, Aa<K::R>>(y, K::MH)
}

/// `U = G_r g G_cᵀ`: a 3 × 3 kernel `g[ky][kx]` to αh × αw.
#[inline(always)]
pub(crate) fn weight_2d<K: Shape>(g: [[V; AMAX]; AMAX]) -> [[V; AMAX]; AMAX] {
    two_d::<Gg<K::C>, Gg<K::R>>(g, 3)
}

/// `dg = G_rᵀ dU G_c`, the adjoint of [`weight_2d`]: αh × αw to 3 × 3.
#[inline(always)]
pub(crate) fn weight_adjoint_2d<K: Shape>(du: [[V; AMAX]; AMAX]) -> [[V; AMAX]; AMAX] {
    two_d::<Gt<K::C>, Gt<K::R>>(du, K::AH)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lanes(v: &[f64]) -> [V; AMAX] {
        let mut x = [Z; AMAX];
        for (i, &s) in v.iter().enumerate() {
            x[i] = [s as f32; LANES];
        }
        x
    }

    /// 1-D identity: Aᵀ[(G g) ⊙ (Bᵀ d)] is the 3-tap correlation of d with g.
    fn check_1d<K: Kind>() {
        let d: Vec<f64> = (0..K::A).map(|i| (i as f64 * 7.0 % 5.0) - 2.0).collect();
        let g = [0.5, -1.25, 2.0];
        let v = K::bt::<V>(lanes(&d));
        let gg = K::g::<V>(lanes(&g));
        let prod: Vec<f64> = (0..K::A)
            .map(|i| gg[i][0] as f64 * v[i][0] as f64)
            .collect();
        let y = K::at::<V>(lanes(&prod));
        for o in 0..K::M {
            let want: f64 = (0..3).map(|k| g[k] * d[o + k]).sum();
            assert!(
                (y[o][0] as f64 - want).abs() < 1e-5,
                "{o}: {} vs {want}",
                y[o][0]
            );
        }
    }

    /// ⟨f x, y⟩ = ⟨x, f* y⟩ for (Aᵀ, A) and (G, Gᵀ).
    fn check_adjoint(
        n: usize,
        m: usize,
        f: fn([V; AMAX]) -> [V; AMAX],
        fa: fn([V; AMAX]) -> [V; AMAX],
    ) {
        let x: Vec<f64> = (0..n).map(|i| i as f64 - 1.5).collect();
        let y: Vec<f64> = (0..m).map(|i| 2.0 * i as f64 + 0.25).collect();
        let fx = f(lanes(&x));
        let fy = fa(lanes(&y));
        let l: f64 = (0..m).map(|i| fx[i][0] as f64 * y[i]).sum();
        let r: f64 = (0..n).map(|i| x[i] * fy[i][0] as f64).sum();
        assert!((l - r).abs() < 1e-4 * l.abs().max(1.0), "{l} vs {r}");
    }

    #[test]
    fn f2_identities() {
        check_1d::<F2>();
        check_adjoint(4, 2, F2::at::<V>, F2::a::<V>);
        check_adjoint(3, 4, F2::g::<V>, F2::gt::<V>);
    }

    #[test]
    fn f3_identities() {
        check_1d::<F3>();
        check_adjoint(5, 3, F3::at::<V>, F3::a::<V>);
        check_adjoint(3, 5, F3::g::<V>, F3::gt::<V>);
    }

    #[test]
    fn f4_identities() {
        check_1d::<F4>();
        check_adjoint(6, 4, F4::at::<V>, F4::a::<V>);
        check_adjoint(3, 6, F4::g::<V>, F4::gt::<V>);
    }
}
