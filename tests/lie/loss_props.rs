//! Loss properties beyond gradients: left invariance of lie-full, hand-computed values, defaults,
//! covariance, prediction, the f32 boundary and degenerate raw quaternions.

use std::f64::consts::PI;

use crate::common::lie::*;
use lieposenet::lie::{quat, so3, Se3};
use lieposenet::loss::{self, PoseLoss, LOSS_NAMES};
use lieposenet::Pose;
use nalgebra::{Matrix6, Vector3, Vector4};
use proptest::prelude::*;

/// Widens f32 values to f64, exactly.
fn widen(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| f64::from(x)).collect()
}

/// The loss's f64 value and gradients (outputs, then parameters) at `out`.
fn eval(l: &dyn PoseLoss, out: &[f64], targets: &[Pose]) -> (f64, Vec<f64>, Vec<Vec<f64>>) {
    let p: Vec<Vec<f64>> = l.params().iter().map(|p| widen(&p.value)).collect();
    let mut d = vec![0.0; out.len()];
    let mut dp: Vec<Vec<f64>> = p.iter().map(|v| vec![0.0; v.len()]).collect();
    let v = l.value_and_grad_f64(out, &p, targets, &mut d, &mut dp);
    (v, d, dp)
}

fn pose(r: nalgebra::Matrix3<f64>, t: [f64; 3]) -> Pose {
    Se3::new(r, Vector3::from(t)).to_pose()
}

proptest! {
    #![proptest_config(proptest_config(200))]

    /// loss(A·μ, A·X) = loss(μ, X) for a random rigid A (μ⁻¹X is unchanged), and so are the
    /// gradients with respect to the covariance outputs and the floor. Tolerance 1e-9 relative:
    /// composing with A rounds R and t at ~1e-16·|t|, which δ and e^{−lv} amplify by ≲ 1e4.
    #[test]
    fn lie_full_left_invariant(
        a in xi(angle()), mu_t in translation(), mu_q in raw_quat(), e in xi(angle_open()),
        lv in prop::array::uniform6(-3.0f64..2.0), o in prop::array::uniform15(-1.0f64..1.0),
    ) {
        let l = loss::build("lie-full").unwrap();
        let mu = Se3::from_quat(&quat::normalize(&mu_q).q, mu_t);
        let x = mu * Se3::exp(&e);
        let a = Se3::exp(&a);
        let outputs = |m: &Se3<f64>, qraw: Vector4<f64>| {
            let mut v: Vec<f64> = m.t.iter().copied().collect();
            v.extend(qraw.iter());
            v.extend(lv);
            v.extend(o);
            v
        };
        let (v0, d0, p0) = eval(l.as_ref(), &outputs(&mu, mu_q), &[x.to_pose()]);
        // A·μ with the raw quaternion rotated too (same norm, so the same normalisation).
        let qa = quat::from_rotation(&a.r);
        let amu = a * mu;
        let (v1, d1, p1) = eval(l.as_ref(), &outputs(&amu, quat::mul(&qa, &mu_q)), &[(a * x).to_pose()]);
        prop_assert!((v0 - v1).abs() <= 1e-9 * (1.0 + v0.abs()), "{v0} vs {v1}");
        for i in 7..28 {
            prop_assert!((d0[i] - d1[i]).abs() <= 1e-9 * (1.0 + d0[i].abs()));
        }
        for i in 0..6 {
            prop_assert!((p0[0][i] - p1[0][i]).abs() <= 1e-9);
        }
    }

    /// Σ from `covariance` inverts UᵀU, is symmetric positive definite; with o = 0 it is
    /// diag(e^{lv}) with lv = logsumexp(p, base). Tolerance 1e-9 relative (f32 outputs, exact
    /// triangular inversion in f64).
    #[test]
    fn lie_full_covariance(lv in prop::array::uniform6(-3.0f32..2.0), o in prop::array::uniform15(-1.0f32..1.0)) {
        let l = loss::build("lie-full").unwrap();
        let mut out = vec![0.5f32, -1.0, 2.0, 0.9, 0.1, -0.2, 0.3];
        out.extend(lv);
        out.extend(o);
        let s = Matrix6::from_fn(|i, j| l.covariance(&out).unwrap()[i][j]);
        prop_assert!((s - s.transpose()).abs().max() <= 1e-12 * s.abs().max());
        prop_assert!(s.cholesky().is_some());
        // UᵀU from its definition, independently of the loss code.
        let base = -3.0f64;
        let lvv: Vec<f64> = lv.iter().map(|&p| (f64::from(p).exp() + base.exp()).ln()).collect();
        let mut u = Matrix6::<f64>::zeros();
        let mut k = 0;
        for i in 0..6 {
            u[(i, i)] = (-0.5 * lvv[i]).exp();
            for j in i + 1..6 {
                u[(i, j)] = u[(i, i)] * f64::from(o[k]);
                k += 1;
            }
        }
        let e = (s * (u.transpose() * u) - Matrix6::identity()).abs().max();
        prop_assert!(e < 1e-9, "{e}");
        let mut out0 = out.clone();
        out0[13..].iter_mut().for_each(|v| *v = 0.0);
        let s0 = l.covariance(&out0).unwrap();
        for i in 0..6 {
            prop_assert!((s0[i][i] - lvv[i].exp()).abs() <= 1e-12 * lvv[i].exp());
        }
    }

    /// predict gives a unit quaternion with w ≥ 0 equal (up to sign) to the normalised output,
    /// and logq's predict inverts MapNet's log.
    #[test]
    fn predict_poses(q in raw_quat(), t in translation()) {
        for name in ["posenet", "posenet-learned", "lie-l1", "lie-l2", "lie-full"] {
            let l = loss::build(name).unwrap();
            let mut out: Vec<f32> = t.iter().chain(q.iter()).map(|&v| v as f32).collect();
            out.resize(l.num_outputs(), 0.0);
            let p = l.predict(&out);
            let qn = Vector4::from(p.q);
            prop_assert!((qn.norm() - 1.0).abs() < 1e-12 && qn[0] >= 0.0);
            let want = quat::normalize(&q.map(|v| f64::from(v as f32))).q;
            prop_assert!((qn - want).norm().min((qn + want).norm()) < 1e-12);
            prop_assert!((Vector3::from(p.t) - t).norm() < 1e-5);
        }
        let qu = quat::normalize(&q).q;
        let lg = quat::log_unit(&qu);
        let out: Vec<f32> = t.iter().chain(lg.iter()).map(|&v| v as f32).collect();
        let p = loss::build("logq").unwrap().predict(&out);
        let qn = Vector4::from(p.q);
        // f32 outputs: 1e-6.
        prop_assert!((qn - qu).norm().min((qn + qu).norm()) < 1e-6 && qn[0] >= 0.0);
    }
}

/// Hand-computed values for one image, from the definitions in docs/reference.md.
#[test]
fn hand_values() {
    let t_gt = [1.0, 2.0, 3.0];
    let rz90 = so3::exp(&Vector3::new(0.0, 0.0, PI / 2.0));
    let target = pose(rz90, t_gt);
    // Prediction: identity rotation, translation off by (0.5, −1, 0).
    let pred7 = [1.5, 1.0, 3.0, 2.0, 0.0, 0.0, 0.0]; // raw q = 2·identity
    let mt2 = (0.25 + 1.0) / 3.0; // mean squared translation error
    let mt1 = 1.5 / 3.0; // mean absolute translation error
    let (c, s) = ((PI / 4.0).cos(), (PI / 4.0).sin()); // q_gt = (c, 0, 0, s)

    // posenet: MSE_t + β·MSE_q, q̂ = (1,0,0,0).
    let l = loss::build("posenet").unwrap();
    let mq = ((1.0 - c).powi(2) + s * s) / 4.0;
    let (v, _, _) = eval(l.as_ref(), &pred7, &[target]);
    assert!((v - (mt2 + loss::DEFAULT_BETA * mq)).abs() < 1e-12);

    // posenet-learned at s_t = 0, s_r = −3.
    let l = loss::build("posenet-learned").unwrap();
    let (v, _, _) = eval(l.as_ref(), &pred7, &[target]);
    assert!((v - (mt2 + 3f64.exp() * mq - 3.0)).abs() < 1e-11);

    // lie-l1 at s_t = −3, s_r = 0: φ = log(Iᵀ Rz90) = (0, 0, π/2), L1 mean = π/6.
    let l = loss::build("lie-l1").unwrap();
    let (v, _, _) = eval(l.as_ref(), &pred7, &[target]);
    assert!((v - (3f64.exp() * mt1 - 3.0 + PI / 6.0)).abs() < 1e-12);

    // lie-l2 at s_t = s_r = −3: mean φ² = (π/2)²/3.
    let l = loss::build("lie-l2").unwrap();
    let (v, _, _) = eval(l.as_ref(), &pred7, &[target]);
    let want = 3f64.exp() * mt2 - 3.0 + 3f64.exp() * (PI / 2.0).powi(2) / 3.0 - 3.0;
    assert!((v - want).abs() < 1e-11);

    // logq at s_t = 0, s_r = −3: output log q = 0, target log q = (0, 0, π/4).
    let l = loss::build("logq").unwrap();
    let (v, _, _) = eval(l.as_ref(), &[1.5, 1.0, 3.0, 0.0, 0.0, 0.0], &[target]);
    assert!((v - (mt1 + 3f64.exp() * (PI / 4.0) / 3.0 - 3.0)).abs() < 1e-12);

    // lie-full, pure translation error, lv = 0 (base = −∞ approximated by −60), o = 0:
    // δ = [μ⁻¹X translation, 0] = [−0.5, 1, 0, 0, 0, 0], loss = ½|δ|².
    let mut l = loss::build("lie-full").unwrap();
    l.params_mut()[0].value = vec![-60.0; 6];
    let target_i = pose(nalgebra::Matrix3::identity(), t_gt);
    let mut out = pred7.to_vec();
    out.extend([0.0; 21]);
    let (v, d, _) = eval(l.as_ref(), &out, &[target_i]);
    assert!((v - 0.5 * 1.25).abs() < 1e-12, "{v}");
    // ∂/∂t = −δ_ρ (μ = (I, t)); ∂/∂lv_i = ½ − ½δ_i².
    assert!((d[0] - 0.5).abs() < 1e-12 && (d[1] + 1.0).abs() < 1e-12);
    assert!((d[7] - (0.5 - 0.125)).abs() < 1e-12 && (d[8] - 0.0).abs() < 1e-12);
    assert!((l.constant() - 6.0 * (2.0 * PI).sqrt().ln()).abs() < 1e-15);
}

/// Names, output counts, parameter names and initial values per docs/reference.md.
#[test]
fn defaults() {
    type Params<'a> = &'a [(&'a str, &'a [f32])];
    let want: [(&str, usize, Params); 6] = [
        ("posenet", 7, &[]),
        (
            "posenet-learned",
            7,
            &[("loss.s_t", &[0.0]), ("loss.s_r", &[-3.0])],
        ),
        ("logq", 6, &[("loss.s_t", &[0.0]), ("loss.s_r", &[-3.0])]),
        ("lie-l1", 7, &[("loss.s_t", &[-3.0]), ("loss.s_r", &[0.0])]),
        ("lie-l2", 7, &[("loss.s_t", &[-3.0]), ("loss.s_r", &[-3.0])]),
        ("lie-full", 28, &[("loss.base", &[-3.0; 6])]),
    ];
    for (i, (name, k, params)) in want.iter().enumerate() {
        assert_eq!(LOSS_NAMES[i], *name);
        let l = loss::build(name).unwrap();
        assert_eq!(l.name(), *name);
        assert_eq!(l.num_outputs(), *k);
        let got: Vec<(&str, &[f32])> = l
            .params()
            .iter()
            .map(|p| (p.name.as_str(), p.value.as_slice()))
            .collect();
        assert_eq!(got, params.to_vec());
        assert_eq!(l.covariance(&vec![0.0; *k]).is_some(), *name == "lie-full");
        assert_eq!(l.constant() != 0.0, *name == "lie-full");
    }
    let err = loss::build("lie").err().unwrap();
    assert!(err.contains("lie-full") && err.contains("\"lie\""), "{err}");
}

/// The f32 interface matches the f64 core to f32 rounding, and rejects nothing valid.
#[test]
fn f32_boundary_matches_f64() {
    for name in LOSS_NAMES {
        let l = loss::build(name).unwrap();
        let k = l.num_outputs();
        let b = 5;
        let out: Vec<f32> = (0..b * k)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
            .collect();
        let targets: Vec<Pose> = (0..b)
            .map(|i| {
                pose(
                    so3::exp(&Vector3::new(0.3 * i as f64, -0.2, 0.1)),
                    [i as f64, 0.5, -1.0],
                )
            })
            .collect();
        let mut d = vec![0.0f32; b * k];
        let mut dp: Vec<Vec<f32>> = l.params().iter().map(|_| Vec::new()).collect();
        let v = l.value_and_grad(&out, &targets, &mut d, &mut dp);
        let (v64, d64, dp64) = eval(l.as_ref(), &widen(&out), &targets);
        assert_eq!(v, v64);
        for (a, b) in d.iter().zip(&d64) {
            assert!(
                (f64::from(*a) - b).abs() <= 1e-7 * b.abs().max(1e-30),
                "{name}"
            );
        }
        for (a, b) in dp.iter().zip(&dp64) {
            assert_eq!(a.len(), b.len());
            for (x, y) in a.iter().zip(b) {
                assert!((f64::from(*x) - y).abs() <= 1e-7 * y.abs().max(1e-30));
            }
        }
    }
}

/// Degenerate inputs the network can produce: raw quaternion 0, tiny, huge; errors of exactly 0
/// and exactly π; the near-identity error where the reference's acos-based backward gave NaN.
/// Everything must stay finite; q = 0 predicts the identity.
#[test]
fn degenerate_inputs_stay_finite() {
    let target_rots = [
        nalgebra::Matrix3::identity(),
        so3::exp(&Vector3::new(1e-9, -2e-9, 0.0)),
        so3::exp(&Vector3::new(0.0, PI, 0.0)),
    ];
    for name in LOSS_NAMES {
        let l = loss::build(name).unwrap();
        let k = l.num_outputs();
        for qraw in [
            [0.0; 4],
            [1e-30, 0.0, 0.0, 0.0],
            [1e-8, 1e-9, 0.0, 0.0],
            [1e30, -1e30, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
        ] {
            for r in &target_rots {
                let mut out = vec![0.1, 0.2, 0.3];
                out.extend_from_slice(if k == 6 { &qraw[..3] } else { &qraw });
                out.resize(k, 0.0);
                let (v, d, dp) = eval(l.as_ref(), &out, &[pose(*r, [0.1, 0.2, 0.3])]);
                assert!(v.is_finite(), "{name} {qraw:?}");
                assert!(
                    d.iter().chain(dp.iter().flatten()).all(|x| x.is_finite()),
                    "{name} {qraw:?} {d:?}"
                );
                let out32: Vec<f32> = out.iter().map(|&v| v as f32).collect();
                let p = l.predict(&out32);
                assert!(p.q.iter().all(|x| x.is_finite()));
            }
        }
        if k != 6 {
            let mut zero = vec![0.0f32; k];
            zero[0] = 1.0;
            zero[3..7].iter_mut().for_each(|v| *v = 0.0);
            assert_eq!(l.predict(&zero).q, [1.0, 0.0, 0.0, 0.0]);
        }
    }
    // Empty batch: zero loss, zero parameter gradient.
    let l = loss::build("lie-full").unwrap();
    let mut dp = vec![vec![1.0f32; 6]];
    assert_eq!(l.value_and_grad(&[], &[], &mut [], &mut dp), 0.0);
    assert_eq!(dp[0], vec![0.0; 6]);
}

/// Why `train` starts lie-full's floor at −9 (docs/uncertainty.md): the network's log-variance
/// outputs get their gradient through σ(p − base). At the state a built-in-scene run reached from
/// the reference's −3 (outputs p ≈ −8.6 under a floor still at −3.05) that share is e^{−5.6}:
/// the network's variances are frozen out and Σ is the floor. Under the floor −9 the same
/// residuals reach the network almost whole.
#[test]
fn lie_full_floor_decides_who_learns_the_variance() {
    let x = Se3::exp(&nalgebra::Vector6::new(
        0.05, -0.02, 0.03, 0.01, 0.02, -0.01,
    ));
    let share = |p: f64, base: f32| -> f64 {
        let mut l = loss::build("lie-full").unwrap();
        l.params_mut()[0].value.iter_mut().for_each(|b| *b = base);
        let mut out = vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
        out.extend([p; 6]);
        out.extend([0.0; 15]);
        let (_, d, dp) = eval(l.as_ref(), &out, &[x.to_pose()]);
        // d lv_i is split between the network's p_i and the floor: their ratio is e^{p − base}.
        (0..6)
            .map(|i| d[7 + i].abs() / (d[7 + i].abs() + dp[0][i].abs()))
            .fold(0.0, f64::max)
    };
    let frozen = share(-8.6, -3.05);
    assert!(frozen < 5e-3, "{frozen}");
    let learning = share(-5.0, lieposenet::loss::FLOOR_INIT);
    assert!(learning > 0.98, "{learning}");
}
