//! χ², F and the regions of a Gaussian or Student-t δ.

/// `ln Γ(x)` for x > 0 (Lanczos, g = 7, 9 terms; |error| < 1e-13 for the half-integers used here).
pub(crate) fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + 7.5;
    for (i, &c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Regularised lower incomplete gamma `P(a, x)`: series for x < a + 1, Lentz's continued
/// fraction for the upper tail otherwise.
fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let lnpre = a * x.ln() - x - ln_gamma(a);
    if x < a + 1.0 {
        let (mut term, mut sum, mut n) = (1.0 / a, 1.0 / a, a);
        for _ in 0..500 {
            n += 1.0;
            term *= x / n;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum.ln() + lnpre).exp()
    } else {
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..500 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-16 {
                break;
            }
        }
        1.0 - (h.ln() + lnpre).exp()
    }
}

/// CDF of χ² with `k` degrees of freedom.
pub fn chi2_cdf(x: f64, k: usize) -> f64 {
    gamma_p(k as f64 / 2.0, x / 2.0)
}

/// Quantile of χ²ₖ: the x with `chi2_cdf(x, k) = p`.
pub fn chi2_quantile(p: f64, k: usize) -> f64 {
    assert!(p > 0.0 && p < 1.0 && k > 0, "chi2_quantile({p}, {k})");
    quantile_of(|x| chi2_cdf(x, k), p, k as f64 + 10.0)
}

/// The x ≥ 0 with `cdf(x) = p`, by bisection (the CDF is monotone), from `[0, hi]` doubled
/// until it holds p.
fn quantile_of(cdf: impl Fn(f64) -> f64, p: f64, mut hi: f64) -> f64 {
    let mut lo = 0.0;
    while cdf(hi) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if cdf(mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Regularised incomplete beta `I_x(a, b)`: its continued fraction (modified Lentz) on the side
/// of `x = (a + 1) / (a + b + 2)` where it converges quickly, the symmetry
/// `I_x(a, b) = 1 − I_{1−x}(b, a)` on the other.
fn beta_i(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front =
        (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_fraction(a, b, x) / a
    } else {
        1.0 - front * beta_fraction(b, a, 1.0 - x) / b
    }
}

/// The continued fraction `1 / (1 + d₁/(1 + d₂/(1 + …)))` of `I_x(a, b)`, with
/// `d_{2m} = m(b − m)x / ((a + 2m − 1)(a + 2m))` and
/// `d_{2m+1} = −(a + m)(a + b + m)x / ((a + 2m)(a + 2m + 1))`.
fn beta_fraction(a: f64, b: f64, x: f64) -> f64 {
    let tiny = 1e-300;
    let clamp = |v: f64| if v.abs() < tiny { tiny } else { v };
    let mut c = 1.0;
    let mut d = 1.0 / clamp(1.0 - (a + b) * x / (a + 1.0));
    let mut h = d;
    for m in 1..1000 {
        let m = m as f64;
        for coef in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 / clamp(1.0 + coef * d);
            c = clamp(1.0 + coef / c);
            h *= d * c;
        }
        if (d * c - 1.0).abs() < 1e-16 {
            break;
        }
    }
    h
}

/// CDF of the squared Mahalanobis distance `d² = δᵀΣ⁻¹δ` of a k-dimensional δ: χ²ₖ when δ is
/// Gaussian with covariance Σ (`dof` None), and when δ is multivariate Student-t with scale
/// matrix Σ and `dof` ν degrees of freedom, `d²/k ~ F(k, ν)`, so
/// `P(d² ≤ x) = I_{x/(x+ν)}(k/2, ν/2)`.
pub fn region_cdf(x: f64, k: usize, dof: Option<f64>) -> f64 {
    match dof {
        None => chi2_cdf(x, k),
        Some(nu) if x > 0.0 => beta_i(k as f64 / 2.0, nu / 2.0, x / (x + nu)),
        Some(_) => 0.0,
    }
}

/// The `d²` bound of the region that holds p: [`region_cdf`]`(q, k, dof) = p`.
pub fn region_quantile(p: f64, k: usize, dof: Option<f64>) -> f64 {
    assert!(p > 0.0 && p < 1.0 && k > 0, "region_quantile({p}, {k})");
    match dof {
        None => chi2_quantile(p, k),
        Some(nu) => {
            assert!(nu > 0.0, "region_quantile: {nu} degrees of freedom");
            quantile_of(|x| region_cdf(x, k, dof), p, k as f64 + 10.0)
        }
    }
}

/// The nominal probabilities of the calibration table: 50 %, 1σ, 90 %, 2σ, 99 %.
pub const LEVELS: [f64; 5] = [0.5, 0.683, 0.9, 0.954, 0.99];
