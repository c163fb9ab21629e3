//! The scalar coefficient functions of θ that SO(3)/SE(3) formulas need.
//!
//! Each has the form `Σ_n (−1)ⁿ num(n) θ²ⁿ / (2n+k)!`. Below θ = 2 we sum 12 terms of that
//! series: the first omitted term is below 3e-18 of the value at θ = 2, under f64 rounding, so
//! f64 and f32 both get full accuracy with no precision-dependent threshold. At θ ≥ 2 the closed
//! forms below lose at most a couple of bits, except `f`, whose closed form cancels ~6× at θ = 2;
//! it keeps its series (16 terms, rounding ≈ 3 ulps, truncation < 1e-23) up to θ = 3.2.

use super::real::{lit, Real};

const TERMS: usize = 12;
/// Switch from series to closed form at θ² = 4 (θ = 2).
const SERIES_MAX_X: f64 = 4.0;
/// `f`'s switch, θ = 3.2, and its term count.
const F_MAX_X: f64 = 10.24;
const F_TERMS: usize = 16;

/// `Σ_{n<TERMS} (−1)ⁿ num(n) xⁿ / (2n+k)!`, by Horner's rule.
fn series<T: Real>(x: T, k: u32, num: fn(u32) -> f64) -> T {
    series_n::<T, TERMS>(x, k, num)
}

fn series_n<T: Real, const N: usize>(x: T, k: u32, num: fn(u32) -> f64) -> T {
    let mut coef = [0.0f64; N];
    let mut fact: f64 = (1..=k).map(f64::from).product();
    for (n, c) in coef.iter_mut().enumerate() {
        let sign = if n % 2 == 0 { 1.0 } else { -1.0 };
        *c = sign * num(n as u32) / fact;
        let m = f64::from(2 * n as u32 + k);
        fact *= (m + 1.0) * (m + 2.0);
    }
    coef.iter()
        .rev()
        .fold(T::zero(), |acc, &c| acc * x + lit::<T>(c))
}

fn one(_: u32) -> f64 {
    1.0
}

#[inline]
fn use_series<T: Real>(x: T) -> bool {
    x < lit::<T>(SERIES_MAX_X)
}

/// `sin θ / θ`.
pub fn a<T: Real>(theta: T) -> T {
    let x = theta * theta;
    if use_series(x) {
        series(x, 1, one)
    } else {
        theta.sin() / theta
    }
}

/// `(1 − cos θ) / θ²`, closed form as `½ (sin(θ/2) / (θ/2))²` (no cancellation).
pub fn b<T: Real>(theta: T) -> T {
    let x = theta * theta;
    if use_series(x) {
        series(x, 2, one)
    } else {
        let h = theta * lit::<T>(0.5);
        let s = h.sin() / h;
        s * s * lit::<T>(0.5)
    }
}

/// `(θ − sin θ) / θ³`.
pub fn c<T: Real>(theta: T) -> T {
    let x = theta * theta;
    if use_series(x) {
        series(x, 3, one)
    } else {
        (T::one() - a(theta)) / x
    }
}

/// `(θ² + 2 cos θ − 2) / (2θ⁴) = (½ − b) / θ²`.
pub fn e<T: Real>(theta: T) -> T {
    let x = theta * theta;
    if use_series(x) {
        series(x, 4, one)
    } else {
        (lit::<T>(0.5) - b(theta)) / x
    }
}

/// `(2θ − 3 sin θ + θ cos θ) / (2θ⁵) = (3c − b) / (2θ²)`.
pub fn f<T: Real>(theta: T) -> T {
    let x = theta * theta;
    if x < lit::<T>(F_MAX_X) {
        series_n::<T, F_TERMS>(x, 5, |n| f64::from(n + 1))
    } else {
        (c(theta) * lit::<T>(3.0) - b(theta)) / (x * lit::<T>(2.0))
    }
}

/// `(2b − a) / θ²`, the numerator of [`d`].
fn g<T: Real>(theta: T) -> T {
    let x = theta * theta;
    if use_series(x) {
        series(x, 4, |n| 2.0 * f64::from(n + 1))
    } else {
        (b(theta) * lit::<T>(2.0) - a(theta)) / x
    }
}

/// `(1 − (θ/2) cot(θ/2)) / θ²`, the φ^φ^ coefficient of J_l⁻¹; equals `g / (2b)`, finite for
/// θ < 2π (b > 0 there).
pub fn d<T: Real>(theta: T) -> T {
    g(theta) / (b(theta) * lit::<T>(2.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    type F64Fn = fn(f64) -> f64;
    type F32Fn = fn(f32) -> f32;

    /// Closed forms evaluated in f64 where they are well conditioned (θ ≥ 0.5: cancellation
    /// costs at most ~1e-12 relative there) against the series, and both sides of θ = 2.
    #[test]
    fn series_match_closed_forms() {
        let closed: [(&str, F64Fn, F64Fn); 6] = [
            ("a", |t| t.sin() / t, a),
            ("b", |t| (1.0 - t.cos()) / (t * t), b),
            ("c", |t| (t - t.sin()) / t.powi(3), c),
            (
                "e",
                |t| (t * t + 2.0 * t.cos() - 2.0) / (2.0 * t.powi(4)),
                e,
            ),
            (
                "f",
                |t| (2.0 * t - 3.0 * t.sin() + t * t.cos()) / (2.0 * t.powi(5)),
                f,
            ),
            ("d", |t| (1.0 - 0.5 * t / (0.5 * t).tan()) / (t * t), d),
        ];
        for (name, cf, sf) in closed {
            for i in 0..=60 {
                let t = 0.5 + 0.045 * f64::from(i); // 0.5 ..= 3.2
                let (x, y) = (cf(t), sf(t));
                assert!((x - y).abs() <= 1e-11 * x.abs(), "{name}({t}): {x} vs {y}");
            }
        }
        // Limits at 0.
        assert_eq!(a(0.0f64), 1.0);
        assert_eq!(b(0.0f64), 0.5);
        assert!((c(0.0f64) - 1.0 / 6.0).abs() < 1e-17);
        assert!((e(0.0f64) - 1.0 / 24.0).abs() < 1e-17);
        assert!((f(0.0f64) - 1.0 / 120.0).abs() < 1e-18);
        assert!((d(0.0f64) - 1.0 / 12.0).abs() < 1e-17);
        // d(π) = 1/π² exactly (cot(π/2) = 0).
        let pi = std::f64::consts::PI;
        assert!((d(pi) - 1.0 / (pi * pi)).abs() < 1e-15);
    }

    /// f32 evaluation keeps f32 accuracy on [0, 3.5], near 0 included: relative 8 ulps (the
    /// worst spot is `f` just past its switch to the closed form at 3.2, ~2× cancellation).
    #[test]
    fn f32_matches_f64() {
        let fs: [(F32Fn, F64Fn); 6] = [(a, a), (b, b), (c, c), (e, e), (f, f), (d, d)];
        for (i, (f32f, f64f)) in fs.iter().enumerate() {
            for k in 0..=400 {
                let t = if k < 100 {
                    1e-8 * 1.2f64.powi(k)
                } else {
                    3.5 * f64::from(k - 100) / 300.0 // past π: f switches form at 3.2
                };
                let t32 = t as f32;
                let want = f64f(f64::from(t32));
                let got = f64::from(f32f(t32));
                assert!(
                    (got - want).abs() <= 8.0 * f64::from(f32::EPSILON) * want.abs(),
                    "fn {i} at {t}: {got} vs {want}"
                );
            }
        }
    }
}
