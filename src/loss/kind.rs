//! [`LossKind`]: which pose loss a run trains with, as one typed value for the CLI (clap),
//! the saved configuration (serde) and the constructor. The names are the ones users type and
//! `metrics.json` stores, so they must never change.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::{
    LieFullLoss, LieL1Loss, LieL2Loss, LogQLoss, PoseLoss, PoseNetLearnedLoss, PoseNetLoss,
    DEFAULT_BETA,
};

/// One of the six pose losses (see the [`crate::loss`] module docs for their output layouts).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, clap::ValueEnum, Serialize, Deserialize)]
pub enum LossKind {
    #[value(name = "posenet")]
    #[serde(rename = "posenet")]
    PoseNet,
    #[value(name = "posenet-learned")]
    #[serde(rename = "posenet-learned")]
    PoseNetLearned,
    #[value(name = "logq")]
    #[serde(rename = "logq")]
    LogQ,
    #[value(name = "lie-l1")]
    #[serde(rename = "lie-l1")]
    LieL1,
    #[value(name = "lie-l2")]
    #[serde(rename = "lie-l2")]
    LieL2,
    #[value(name = "lie-full")]
    #[serde(rename = "lie-full")]
    LieFull,
}

impl LossKind {
    /// Every kind, in the order the CLI lists them.
    pub const ALL: [LossKind; 6] = [
        LossKind::PoseNet,
        LossKind::PoseNetLearned,
        LossKind::LogQ,
        LossKind::LieL1,
        LossKind::LieL2,
        LossKind::LieFull,
    ];

    /// The user-visible name (`"lie-full"` etc.), the same as [`PoseLoss::name`].
    pub const fn as_str(self) -> &'static str {
        match self {
            LossKind::PoseNet => "posenet",
            LossKind::PoseNetLearned => "posenet-learned",
            LossKind::LogQ => "logq",
            LossKind::LieL1 => "lie-l1",
            LossKind::LieL2 => "lie-l2",
            LossKind::LieFull => "lie-full",
        }
    }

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

impl fmt::Display for LossKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for LossKind {
    type Err = String;

    /// The kind named `s`; the error lists the accepted names.
    fn from_str(s: &str) -> Result<LossKind, String> {
        LossKind::ALL
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| {
                format!(
                    "unknown loss {s:?}; expected one of {}",
                    super::LOSS_NAMES.join(", ")
                )
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_through_every_interface() {
        for (k, name) in LossKind::ALL.into_iter().zip(super::super::LOSS_NAMES) {
            assert_eq!(k.as_str(), name);
            assert_eq!(k.to_string(), name);
            assert_eq!(name.parse::<LossKind>(), Ok(k));
            assert_eq!(k.build().name(), name);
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
