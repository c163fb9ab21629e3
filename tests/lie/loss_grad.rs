//! Every loss gradient, with respect to the network outputs and to the loss's own parameters,
//! against a central finite difference of the f64 loss, over the whole error-angle range.
//!
//! Each case draws one error scale σ per image from `angle_fd()` (uniform on [0, π), within 1e-7
//! and 1e-4 of 0, within 1e-4 of π, exact 0): the rotation error angle is σ; for σ < 1e-3 the
//! translation error is also ~σ and s_t = s_r = 0, so the loss itself is ~σ and FD rounding does
//! not swamp the tiny gradients being checked (the lie-level tests cover the Jacobians at O(1)).
//!
//! Step: h = 1e-6 for the smooth losses. The L1 losses (logq, lie-l1) have kinks where a residual
//! component is 0; their components are ≥ 0.1·σ and one step moves them by ≤ 7h, so they use
//! h = min(1e-6, 1e-2·σ_min) and draw σ ≥ 1e-7 (at exact 0 the gradient is sign(0) = 0, which a
//! central difference only reproduces to O(h)).
//! Tolerance per entry: 1e-6·max|g| (relative agreement) + 20·ε·(S + W₁)/h (FD rounding: S is the
//! size of the loss's partial sums; for L1, W₁ = the largest weight, as |φᵢ| carries the ~ε
//! absolute rounding of the rotation matrices) + 10·h²·W (truncation, W = the largest weight
//! e^{−s}, β, e^{−lv} in play). Where the rounding floor dominates (errors near 1e-7, where the
//! gradient itself is ~1e-7 for the smooth losses) the lie-level Jacobian tests, exact to 1e-7 on
//! O(1) entries at those angles, carry the accuracy claim.

use crate::common::lie::*;
use lieposenet::lie::{quat, so3, Se3};
use lieposenet::loss;
use lieposenet::Pose;
use nalgebra::{Vector3, Vector4};
use proptest::prelude::*;

#[derive(Clone, Debug)]
struct Image {
    t: Vector3<f64>,
    q: Vector4<f64>,
    qscale: f64,
    axis: Vector3<f64>,
    sigma: f64,
    dt_dir: Vector3<f64>,
    dt_mag: f64,
    lv: [f64; 6],
    o: [f64; 15],
}

fn image(l1: bool) -> impl Strategy<Value = Image> {
    // L1 losses: exact 0 sits on the kink (the gradient there is sign(0) = 0, which a central
    // difference only reproduces to O(h)), so their smallest σ is 1e-7.
    let sigma = if l1 {
        angle_fd().prop_map(|s| s.max(1e-7)).boxed()
    } else {
        angle_fd().boxed()
    };
    (
        translation(),
        unit_quat(),
        raw_quat_scale(),
        unit3_off_axes(),
        sigma,
        unit3_off_axes(),
        0.5f64..2.0,
        prop::array::uniform6(-4.0f64..2.0),
        prop::array::uniform15(-1.0f64..1.0),
    )
        .prop_map(|(t, q, qscale, axis, sigma, dt_dir, dt_mag, lv, o)| Image {
            t,
            q,
            qscale,
            axis,
            sigma,
            dt_dir,
            dt_mag,
            lv,
            o,
        })
}

impl Image {
    fn tiny(&self) -> bool {
        self.sigma < 1e-3
    }
    /// Ground truth: rotation R_pred·exp(σ a), translation t_pred − dt.
    fn target(&self) -> Pose {
        let r = quat::to_rotation(&self.q) * so3::exp(&(self.axis * self.sigma));
        let mag = if self.tiny() {
            self.sigma * self.dt_mag
        } else {
            self.dt_mag
        };
        Se3::new(r, self.t - self.dt_dir * mag).to_pose()
    }
    fn outputs(&self, name: &str, target: &Pose) -> Vec<f64> {
        let mut out: Vec<f64> = self.t.iter().copied().collect();
        if name == "logq" {
            // Log-quaternion output σ/2·a away from the target's (MapNet log is half-angle).
            let lg = quat::log_unit(&Vector4::from(target.q));
            out.extend((lg + self.axis * (0.5 * self.sigma)).iter());
        } else {
            out.extend((self.q * self.qscale).iter());
        }
        if name == "lie-full" {
            out.extend(self.lv);
            out.extend(self.o);
        }
        out
    }
}

fn case(l1: bool) -> impl Strategy<Value = (Vec<Image>, [f64; 2], [f64; 6])> {
    (
        prop::collection::vec(image(l1), 1..4),
        prop::array::uniform2(-3.0f64..1.0),
        prop::array::uniform6(-4.0f64..1.0),
    )
}

fn check(name: &str, imgs: &[Image], s: [f64; 2], base: [f64; 6]) -> Result<(), TestCaseError> {
    let lossf = loss::build(name).unwrap();
    let l1 = matches!(name, "logq" | "lie-l1");
    let tiny = imgs.iter().any(Image::tiny);
    let targets: Vec<Pose> = imgs.iter().map(Image::target).collect();
    let outputs: Vec<f64> = imgs
        .iter()
        .zip(&targets)
        .flat_map(|(im, t)| im.outputs(name, t))
        .collect();
    let params: Vec<Vec<f64>> = match lossf.params().len() {
        0 => vec![],
        2 if tiny => vec![vec![0.0], vec![0.0]],
        2 => vec![vec![s[0]], vec![s[1]]],
        _ => vec![base.to_vec()],
    };
    let eval = |o: &[f64], p: &[Vec<f64>]| {
        let mut d = vec![0.0; o.len()];
        let mut dp: Vec<Vec<f64>> = p.iter().map(|v| vec![0.0; v.len()]).collect();
        let v = lossf.value_and_grad_f64(o, p, &targets, &mut d, &mut dp);
        (v, d, dp)
    };
    let (val, g, gp) = eval(&outputs, &params);
    prop_assert!(val.is_finite() && g.iter().all(|v| v.is_finite()));

    let sigma_min = imgs.iter().map(|i| i.sigma).fold(f64::INFINITY, f64::min);
    let h = if l1 {
        (1e-2 * sigma_min).min(1e-6)
    } else {
        1e-6
    };
    let ps: f64 = params.iter().flatten().map(|v| v.abs()).sum();
    let lv_sum: f64 = imgs.iter().flat_map(|i| i.lv).map(f64::abs).sum::<f64>()
        * f64::from(u8::from(name == "lie-full"));
    let scale_s = val.abs() + ps + lv_sum + 1e-300;
    let w = params
        .iter()
        .flatten()
        .map(|v| (-v).exp())
        .fold(1.0, f64::max)
        .max(if name == "lie-full" {
            4f64.exp() * 2.0
        } else {
            1.0
        })
        * if name == "posenet" {
            loss::DEFAULT_BETA
        } else {
            1.0
        };
    let gmax = g
        .iter()
        .chain(gp.iter().flatten())
        .map(|v| v.abs())
        .fold(0.0, f64::max);
    let w1 = if l1 { w } else { 0.0 };
    let tol =
        |hh: f64| 1e-6 * gmax + 20.0 * f64::EPSILON * (scale_s + w1) / hh + 10.0 * hh * hh * w;

    let fd = fd_jacobian(&outputs, h, |o| vec![eval(o, &params).0]);
    for (i, col) in fd.iter().enumerate() {
        prop_assert!(
            (col[0] - g[i]).abs() <= tol(h),
            "{name}: d/dout[{i}] analytic {} vs fd {} (h {h:e}, tol {:e})",
            g[i],
            col[0],
            tol(h)
        );
    }
    // Loss parameters enter smoothly (e^{−s}·m + s, logsumexp): a plain 1e-6 step.
    let hp = 1e-6;
    for (k, p) in params.iter().enumerate() {
        let fd = fd_jacobian(p, hp, |x| {
            let mut pp = params.clone();
            pp[k] = x.to_vec();
            vec![eval(&outputs, &pp).0]
        });
        for (i, col) in fd.iter().enumerate() {
            prop_assert!(
                (col[0] - gp[k][i]).abs() <= tol(hp),
                "{name}: d/dparam[{k}][{i}] analytic {} vs fd {}",
                gp[k][i],
                col[0]
            );
        }
    }
    Ok(())
}

/// One property test per loss: `test: "loss name", l1` checks that loss's gradients on
/// `case(l1)` inputs, 150 cases each.
macro_rules! grad_tests {
    ($($test:ident: $loss:literal, $l1:literal;)*) => {
        proptest! {
            #![proptest_config(proptest_config(150))]
            $(
                #[test]
                fn $test((imgs, s, b) in case($l1)) { check($loss, &imgs, s, b)?; }
            )*
        }
    };
}

grad_tests! {
    posenet_grad: "posenet", false;
    posenet_learned_grad: "posenet-learned", false;
    logq_grad: "logq", true;
    lie_l1_grad: "lie-l1", true;
    lie_l2_grad: "lie-l2", false;
    lie_full_grad: "lie-full", false;
}
