//! Every loss by [`LossKind`] (or by name), with its default hyper-parameters.

use super::kind::LossKind;
use super::lie_full::LieFullLoss;
use super::lie_l1::LieL1Loss;
use super::lie_l2::LieL2Loss;
use super::logq::LogQLoss;
use super::pose_loss::PoseLoss;
use super::posenet::{PoseNetLoss, DEFAULT_BETA};
use super::posenet_learned::PoseNetLearnedLoss;

/// A loss by name, with the default hyper-parameters and initial values of `docs/reference.md`
/// (see [`LossKind::build`]).
pub fn build(name: &str) -> Result<Box<dyn PoseLoss>, String> {
    Ok(name.parse::<LossKind>()?.build())
}

impl LossKind {
    /// The loss with the default hyper-parameters and initial values of `docs/reference.md`.
    pub fn build(self) -> Box<dyn PoseLoss> {
        match self {
            LossKind::PoseNet => Box::new(PoseNetLoss::new(DEFAULT_BETA)),
            LossKind::PoseNetLearned => Box::new(PoseNetLearnedLoss::new()),
            LossKind::LogQ => Box::new(LogQLoss::new()),
            LossKind::LieL1 => Box::new(LieL1Loss::new()),
            LossKind::LieL2 => Box::new(LieL2Loss::new()),
            LossKind::LieFull => Box::new(LieFullLoss::new()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::loss::kind::LOSS_NAMES;

    #[test]
    fn names_round_trip_through_every_interface() {
        for (k, name) in LossKind::ALL.iter().copied().zip(LOSS_NAMES) {
            assert_eq!(k.as_str(), name);
            assert_eq!(k.to_string(), name);
            assert_eq!(name.parse::<LossKind>(), Ok(k));
            let built = k.build();
            assert_eq!(built.name(), name);
            assert_eq!(built.kind(), k);
            assert_eq!(built.num_outputs(), k.num_outputs());
            let json = serde_json::to_string(&k).unwrap();
            assert_eq!(json, format!("\"{name}\""));
            assert_eq!(serde_json::from_str::<LossKind>(&json).unwrap(), k);
            let v = <LossKind as clap::ValueEnum>::from_str(name, false);
            assert_eq!(v, Ok(k));
        }
        assert_eq!(
            "mse".parse::<LossKind>().unwrap_err(),
            "unknown loss \"mse\"; expected one of posenet, posenet-learned, logq, lie-l1, \
             lie-l2, lie-full"
        );
    }
}
