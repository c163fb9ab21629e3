//! Pose losses. Each gives the batch-mean loss, its exact gradient with respect to the network
//! outputs and with respect to its own learnable parameters, in closed form (no tape).
//!
//! Output layout per image (K numbers, row-major over the batch):
//! - `posenet`, `posenet-learned`, `lie-l1`, `lie-l2`: `t(3), q(4)`, q raw `[w, x, y, z]`,
//!   normalised inside the loss;
//! - `logq`: `t(3), log q(3)` (MapNet's half-angle quaternion log);
//! - `lie-full`: `t(3), q(4), lv(6), o(15)` (see `lie_full.rs`).
//!
//! "Mean" follows PyTorch's default reduction: over the batch *and* the components (e.g. MSE of
//! the B×3 translations), except `lie-full`, which is a mean over the batch of per-image NLLs.
//! Everything is computed in f64 and cast to f32 at the boundary.

mod common;
mod kind;
mod learned;
mod lie_full;
mod lie_l1;
mod lie_l2;
mod logq;
mod pose_loss;
mod posenet;
mod posenet_learned;
mod registry;
mod two_term;

pub use kind::{LossKind, LOSS_NAMES};
pub use learned::{Kind as LearnedKind, Learned};
pub use lie_full::{set_floor_init, FloorError, LieFullLoss, FLOOR_INIT};
pub use lie_l1::LieL1Loss;
pub use lie_l2::LieL2Loss;
pub use logq::LogQLoss;
pub use pose_loss::{LossBatch, LossParam, PoseLoss};
pub use posenet::{PoseNetLoss, DEFAULT_BETA};
pub use posenet_learned::PoseNetLearnedLoss;
pub use registry::build;
pub use two_term::{Penalty, RotResidual};
