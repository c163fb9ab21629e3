//! Coverage against the nominal levels, and the post-hoc per-block scale fitted by maximum likelihood.

use super::distributions::region_quantile;
use super::error::{Result, UncertaintyError};
use super::frame::Frame;
use super::novelty::{with_novelty, FeatureNovelty};
use nalgebra::{Matrix3, Matrix6, Vector3};
use serde::{Deserialize, Serialize};

/// Share of `d2` (of k-dimensional δ) in the region of each level: at or under the χ²ₖ
/// quantile, or for a Student-t with `dof` degrees of freedom its [`region_quantile`].
pub fn coverage(d2: &[f64], k: usize, levels: &[f64], dof: Option<f64>) -> Vec<f64> {
    levels
        .iter()
        .map(|&p| {
            let q = region_quantile(p, k, dof);
            d2.iter().filter(|&&d| d <= q).count() as f64 / d2.len().max(1) as f64
        })
        .collect()
}

/// Whether the regions hold the share they claim.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Coverage within 3 binomial standard errors of nominal at every level.
    Calibrated,
    /// Coverage below nominal: Σ too small.
    OverConfident,
    /// Coverage above nominal: Σ too wide.
    UnderConfident,
}

impl std::fmt::Display for Verdict {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Verdict::Calibrated => "calibrated",
            Verdict::OverConfident => "over-confident (Σ too small)",
            Verdict::UnderConfident => "under-confident (Σ too wide)",
        })
    }
}

/// Verdict from the coverage at `levels` over `n` frames: a level is off when it lies more than
/// 3 binomial standard errors `√(p(1−p)/n)` from p; the sign of the largest deviation decides.
pub fn verdict(cov: &[f64], levels: &[f64], n: usize) -> Verdict {
    let mut worst = 0.0f64;
    for (&c, &p) in cov.iter().zip(levels) {
        let z = (c - p) / (p * (1.0 - p) / n.max(1) as f64).sqrt();
        if z.abs() > worst.abs() {
            worst = z;
        }
    }
    if worst < -3.0 {
        Verdict::OverConfident
    } else if worst > 3.0 {
        Verdict::UnderConfident
    } else {
        Verdict::Calibrated
    }
}

/// Post-hoc calibration: `Σ' = D Σ D`, `D = diag(√s_ρ·I₃, √s_φ·I₃)`, i.e. Σ_ρρ scaled by s_ρ,
/// Σ_φφ by s_φ and the cross block by √(s_ρ s_φ).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub scale_rho: f64,
    pub scale_phi: f64,
    /// Frames it was fitted on.
    pub frames: usize,
    /// 90th percentiles of `√tr Σ'_ρρ` (m) and `√tr Σ'_φφ` (rad) on the test split after
    /// calibration: `predict` flags frames above them (top decile).
    #[serde(default)]
    pub top_decile: Option<(f64, f64)>,
    /// Fitted on the predictive Σ with the [`FeatureNovelty`] term (`Σ_net + ν²·Σ̄`), which
    /// it then scales; false: on the network's Σ alone.
    #[serde(default)]
    pub with_novelty: bool,
    /// The predictive Σ it was fitted on also had the neighbour term (`+ M`); false for
    /// calibrations written before it existed.
    #[serde(default)]
    pub with_neighbours: bool,
    /// Fitted on the image-novelty Σ ([`super::ImageNovelty`], `train --calibrate-folds`),
    /// which it then scales in place of the network's; false for calibrations written before
    /// it existed.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub with_image: bool,
    /// δ's distribution: multivariate Student-t with this many degrees of freedom and scale
    /// matrix Σ' (its regions from [`region_quantile`]); None, and in calibrations written
    /// before it existed: Gaussian with covariance Σ'.
    #[serde(default)]
    pub dof: Option<f64>,
    /// Fitted on whole held-out recordings, scored by `folds` models each trained without
    /// them (`train --calibrate-folds`); None: on held-out frames of the training recordings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub folds: Option<usize>,
    /// With `folds`: the best mean negative log-likelihood per frame of the left-out folds
    /// under the network's Σ alone, with the novelty term, with the novelty and neighbour
    /// terms, under the image-novelty Σ, and under it with the neighbour term (None where not
    /// tried), the evidence the choice was made on.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "fold_nll_compat"
    )]
    pub fold_nll: Option<[Option<f64>; 5]>,
    /// With `folds` and `with_novelty`: the novelty weights `(w_ρ, w_φ)` fitted with the scales
    /// (already folded into the stored Σ̄).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub novelty_weights: Option<(f64, f64)>,
}

/// Reads [`Calibration::fold_nll`] as written, or as the two to four Σ of builds before
/// the later candidates, whose entries are then None.
fn fold_nll_compat<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Option<[Option<f64>; 5]>, D::Error> {
    let v: Option<Vec<Option<f64>>> = Option::deserialize(d)?;
    match v {
        None => Ok(None),
        Some(v) if (2..=5).contains(&v.len()) => {
            Ok(Some(std::array::from_fn(|i| v.get(i).copied().flatten())))
        }
        Some(other) => Err(serde::de::Error::invalid_length(
            other.len(),
            &"2 to 5 likelihoods",
        )),
    }
}

/// `eval --uncertainty` writes the overall `Summary` of a run folder here; `report` plots it.
pub const SUMMARY_FILE: &str = "uncertainty.json";

/// `eval --uncertainty` writes every scored frame here (one row each), for users' own plots
/// and fits: see `write_frames_csv`.
pub const FRAMES_FILE: &str = "uncertainty_frames.csv";

/// Key of the calibration in a checkpoint's `extra` map.
pub const CHECKPOINT_KEY: &str = "uncertainty_calibration";

impl Calibration {
    pub fn identity() -> Self {
        Calibration {
            scale_rho: 1.0,
            scale_phi: 1.0,
            frames: 0,
            top_decile: None,
            with_novelty: false,
            with_neighbours: false,
            with_image: false,
            dof: None,
            folds: None,
            fold_nll: None,
            novelty_weights: None,
        }
    }

    /// `D Σ D`.
    pub fn apply(&self, sigma: &[[f64; 6]; 6]) -> [[f64; 6]; 6] {
        let d = |i: usize| {
            if i < 3 {
                self.scale_rho.sqrt()
            } else {
                self.scale_phi.sqrt()
            }
        };
        std::array::from_fn(|i| std::array::from_fn(|j| d(i) * sigma[i][j] * d(j)))
    }

    pub fn apply_frame(&self, f: &Frame) -> Frame {
        let s: [[f64; 6]; 6] = std::array::from_fn(|i| std::array::from_fn(|j| f.sigma[(i, j)]));
        let s = self.apply(&s);
        Frame {
            sigma: Matrix6::from_fn(|i, j| s[i][j]),
            ..f.clone()
        }
    }

    /// Maximum-likelihood fit of `(s_ρ, s_φ)` under δ ~ N(0, DΣD): [`Calibration::fit_with`]
    /// with no degrees of freedom.
    pub fn fit(frames: &[Frame]) -> Result<Calibration> {
        Calibration::fit_with(frames, None)
    }

    /// Maximum-likelihood fit of `(s_ρ, s_φ)` under δ ~ N(0, DΣD) (`dof` None) or δ
    /// multivariate Student-t with scale matrix DΣD and `dof` ν degrees of freedom.
    /// With `a = s_ρ^{−½}`, `b = s_φ^{−½}` and δ's Mahalanobis parts `A = δ_ρᵀPδ_ρ`,
    /// `B = δ_ρᵀPδ_φ`, `C = δ_φᵀPδ_φ` (P = Σ⁻¹), frame i's `d² = a²A + 2abB + b²C`.
    /// Gaussian NLL: `½Σd² − 3N(ln a + ln b)`, strictly convex for a, b > 0, so damped Newton in
    /// (a, b) from the closed-form one-scale fit converges to the unique minimum. Student-t NLL:
    /// `Σ (ν+6)/2 · ln(1 + d²/ν) − 3N(ln a + ln b)`, minimised by EM: each round weights frame i
    /// by `(ν + 6) / (ν + d²ᵢ)` at the current scales and solves the weighted Gaussian problem
    /// (the same Newton), which never raises the NLL. Frames whose Σ is not positive definite
    /// are skipped.
    pub fn fit_with(frames: &[Frame], dof: Option<f64>) -> Result<Calibration> {
        let mut parts: Vec<[f64; 3]> = Vec::with_capacity(frames.len());
        for f in frames {
            let Some(c) = f.sigma.cholesky() else {
                continue;
            };
            let p = c.inverse();
            let r: Vector3<f64> = f.delta.fixed_rows::<3>(0).into();
            let q: Vector3<f64> = f.delta.fixed_rows::<3>(3).into();
            let prr: Matrix3<f64> = p.fixed_view::<3, 3>(0, 0).into();
            let prq: Matrix3<f64> = p.fixed_view::<3, 3>(0, 3).into();
            let pqq: Matrix3<f64> = p.fixed_view::<3, 3>(3, 3).into();
            parts.push([r.dot(&(prr * r)), r.dot(&(prq * q)), q.dot(&(pqq * q))]);
        }
        if parts.is_empty() {
            return Err(UncertaintyError::Fit(
                "no frames with a positive-definite covariance to calibrate on".into(),
            ));
        }
        if let Some(nu) = dof {
            if !(nu.is_finite() && nu > 0.0) {
                return Err(UncertaintyError::Fit(format!(
                    "a Student-t calibration needs positive degrees of freedom (got {nu})"
                )));
            }
        }
        let weighted = |w: &dyn Fn(&[f64; 3]) -> f64| {
            parts.iter().fold([0.0; 3], |acc, p| {
                let u = w(p);
                [acc[0] + u * p[0], acc[1] + u * p[1], acc[2] + u * p[2]]
            })
        };
        let [sa, sb, sc] = weighted(&|_| 1.0);
        if !(sa > 0.0 && sc > 0.0) {
            return Err(UncertaintyError::Fit(
                "calibration frames have zero error; nothing to fit".into(),
            ));
        }
        let nf = parts.len() as f64;
        let (mut a, mut b) = newton_scales([sa, sb, sc], nf);
        if let Some(nu) = dof {
            for _ in 0..1000 {
                let sums = weighted(&|p| {
                    (nu + 6.0) / (nu + a * a * p[0] + 2.0 * a * b * p[1] + b * b * p[2])
                });
                let (na, nb) = newton_scales(sums, nf);
                let moved = ((na - a) / a).abs().max(((nb - b) / b).abs());
                (a, b) = (na, nb);
                if moved < 1e-12 {
                    break;
                }
            }
        }
        Ok(Calibration {
            scale_rho: 1.0 / (a * a),
            scale_phi: 1.0 / (b * b),
            frames: parts.len(),
            top_decile: None,
            with_novelty: false,
            with_neighbours: false,
            with_image: false,
            dof,
            folds: None,
            fold_nll: None,
            novelty_weights: None,
        })
    }
}

/// The (a, b) that minimise `½(a²A + 2abB + b²C) − 3N(ln a + ln b)` for sums `[A, B, C]` with
/// A, C > 0. Its Hessian `[[A + 3N/a², B], [B, C + 3N/b²]]` is positive definite for a, b > 0
/// (A C ≥ B²), so Newton's step in (a, b) always descends; it is halved until it keeps a, b > 0
/// and lowers the objective. (In (ln a, ln b) the Hessian can be indefinite when the blocks need
/// very different scales.) Start: one common scale, a = b = √(6N / (A + 2B + C)).
fn newton_scales([sa, sb, sc]: [f64; 3], nf: f64) -> (f64, f64) {
    let f = |a: f64, b: f64| {
        0.5 * (a * a * sa + 2.0 * a * b * sb + b * b * sc) - 3.0 * nf * (a.ln() + b.ln())
    };
    let a0 = (6.0 * nf / (sa + 2.0 * sb + sc)).sqrt();
    let (mut a, mut b) = (a0, a0);
    for _ in 0..200 {
        let ga = a * sa + b * sb - 3.0 * nf / a;
        let gb = b * sc + a * sb - 3.0 * nf / b;
        let haa = sa + 3.0 * nf / (a * a);
        let hbb = sc + 3.0 * nf / (b * b);
        let det = haa * hbb - sb * sb;
        let da = (hbb * ga - sb * gb) / det;
        let db = (haa * gb - sb * ga) / det;
        let f0 = f(a, b);
        let mut t = 1.0;
        while t > 1e-12 {
            let (na, nb) = (a - t * da, b - t * db);
            if na > 0.0 && nb > 0.0 && f(na, nb) <= f0 {
                break;
            }
            t *= 0.5;
        }
        if t <= 1e-12 {
            break;
        }
        a -= t * da;
        b -= t * db;
        if (t * da / a).abs().max((t * db / b).abs()) < 1e-13 {
            break;
        }
    }
    (a, b)
}

impl Calibration {
    /// The frames as this calibration scores them: Σ formed from the network's Σ (`net`) and,
    /// when the calibration was fitted with it, the novelty term, then scaled.
    pub fn calibrated(
        &self,
        net: &[Frame],
        feats: &[Vec<f32>],
        nov: Option<&FeatureNovelty>,
    ) -> Vec<Frame> {
        let pre = match nov.filter(|_| self.with_novelty) {
            Some(n) => with_novelty(net, feats, n),
            None => net.to_vec(),
        };
        pre.iter().map(|f| self.apply_frame(f)).collect()
    }
}

/// `predict`'s uncertainty fields for one image: Σ (calibrated when a calibration is stored),
/// per-axis 1σ in metres and degrees, the spreads `√tr Σ_ρρ` (m) and `√tr Σ_φφ` (°), and, when
/// the calibration recorded the test split's top decile, whether this frame is in it.
pub(crate) fn describe_covariance(
    j: &mut serde_json::Value,
    sigma: &[[f64; 6]; 6],
    cal: Option<&Calibration>,
) {
    let s = cal.map(|c| c.apply(sigma)).unwrap_or(*sigma);
    let sd: Vec<f64> = (0..6).map(|i| s[i][i].max(0.0).sqrt()).collect();
    let spread_t = (s[0][0] + s[1][1] + s[2][2]).max(0.0).sqrt();
    let spread_r = (s[3][3] + s[4][4] + s[5][5]).max(0.0).sqrt();
    j["covariance_rho_phi"] = serde_json::json!(s);
    j["covariance_calibrated"] = serde_json::json!(cal.is_some());
    // With a Student-t calibration Σ is the t's scale matrix: the p-region of the 6-D pose is
    // δᵀΣ⁻¹δ ≤ 6·F⁻¹(p; 6, ν), which `region_quantile` gives.
    match cal.and_then(|c| c.dof) {
        Some(nu) => {
            j["distribution"] = serde_json::json!("student-t");
            j["dof"] = serde_json::json!(nu);
        }
        None => j["distribution"] = serde_json::json!("gaussian"),
    }
    j["sigma_translation_m"] = serde_json::json!(&sd[..3]);
    j["sigma_rotation_deg"] =
        serde_json::json!(sd[3..].iter().map(|v| v.to_degrees()).collect::<Vec<_>>());
    j["spread_translation_m"] = serde_json::json!(spread_t);
    j["spread_rotation_deg"] = serde_json::json!(spread_r.to_degrees());
    if let Some((t90, r90)) = cal.and_then(|c| c.top_decile) {
        j["uncertain_top_decile"] = serde_json::json!(spread_t > t90 || spread_r > r90);
    }
}
