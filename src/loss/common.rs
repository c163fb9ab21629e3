//! Pieces shared by the losses over a `t(3), q(4)` head: buffer checks, the normalised
//! quaternion with its tangent Jacobian, and the pose conversions.

use nalgebra::{Matrix3, Matrix3x4, Vector3, Vector4};

use super::kind::LossKind;
use super::pose_loss::LossBatch;
use crate::lie::quat;
use crate::pose::Pose;

/// Panics (programmer error) unless the batch's buffers fit `targets.len()` images of `kind`'s
/// outputs and parameters of lengths `n_params`.
pub(super) fn check_shapes(kind: LossKind, n_params: &[usize], b: &LossBatch<'_>) {
    let (name, k) = (kind.as_str(), kind.num_outputs());
    let LossBatch {
        outputs,
        params,
        targets,
        ..
    } = *b;
    let (d_out, d_params) = (&*b.d_out, &*b.d_params);
    assert_eq!(
        outputs.len(),
        targets.len() * k,
        "{name}: outputs must be B*{k}"
    );
    assert_eq!(d_out.len(), outputs.len(), "{name}: d_out length");
    assert_eq!(params.len(), n_params.len(), "{name}: parameter count");
    assert_eq!(d_params.len(), n_params.len(), "{name}: d_params count");
    for (i, &n) in n_params.iter().enumerate() {
        assert_eq!(params[i].len(), n, "{name}: parameter {i} length");
        assert_eq!(d_params[i].len(), n, "{name}: d_params[{i}] length");
    }
}

/// The rotation part of a `t(3), q(4)` head.
pub(super) struct QuatHead {
    pub(super) r: Matrix3<f64>,
    /// `R(q + dq) ≈ R exp((D dq)^)`.
    pub(super) tangent: Matrix3x4<f64>,
}

impl QuatHead {
    pub(super) fn new(raw: &[f64]) -> Self {
        let raw = Vector4::new(raw[0], raw[1], raw[2], raw[3]);
        let q = quat::normalize(&raw).q;
        QuatHead {
            r: quat::to_rotation(&q),
            tangent: quat::tangent_jacobian(&raw),
        }
    }
}

/// Predicted pose from `t(3)` and a raw quaternion (normalised, `w ≥ 0`).
pub(super) fn pose_from_tq(t: &[f32], q: &[f32]) -> Pose {
    let raw = Vector4::new(q[0], q[1], q[2], q[3]).map(f64::from);
    let mut q = quat::normalize(&raw).q;
    if q[0] < 0.0 {
        q = -q;
    }
    Pose {
        t: [t[0], t[1], t[2]].map(f64::from),
        q: q.into(),
    }
}

/// Target rotation and translation (quaternion normalised).
pub(super) fn target_rt(p: &Pose) -> (Matrix3<f64>, Vector3<f64>) {
    let q = quat::normalize(&Vector4::from(p.q)).q;
    (quat::to_rotation(&q), Vector3::from(p.t))
}
