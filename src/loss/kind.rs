//! [`LossKind`]: which pose loss a run trains with, as one typed value for the CLI (clap),
//! the saved configuration (serde) and the constructor. The names are the ones users type and
//! `metrics.json` stores, so they must never change.

use crate::model::cli_enum::cli_enum;

cli_enum! {
    /// One of the six pose losses (see the [`crate::loss`] module docs for their output layouts).
    pub enum LossKind {
        PoseNet = "posenet",
        PoseNetLearned = "posenet-learned",
        LogQ = "logq",
        LieL1 = "lie-l1",
        LieL2 = "lie-l2",
        LieFull = "lie-full",
    }
    parse_error = |s| format!("unknown loss {s:?}; expected one of {}", LOSS_NAMES.join(", "));
}

/// The user-visible loss names, in [`LossKind::ALL`]'s order (a clap `value_parser` list).
pub const LOSS_NAMES: [&str; 6] = [
    LossKind::ALL[0].as_str(),
    LossKind::ALL[1].as_str(),
    LossKind::ALL[2].as_str(),
    LossKind::ALL[3].as_str(),
    LossKind::ALL[4].as_str(),
    LossKind::ALL[5].as_str(),
];

impl LossKind {
    /// Network outputs per image, K (see the [`crate::loss`] module docs for the layouts).
    pub const fn num_outputs(self) -> usize {
        match self {
            LossKind::LogQ => 6,
            LossKind::LieFull => 28,
            LossKind::PoseNet | LossKind::PoseNetLearned | LossKind::LieL1 | LossKind::LieL2 => 7,
        }
    }
}
