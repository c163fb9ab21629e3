//! Differentiable ops: one file each, forward and backward side by side.
//!
//! Every op takes its input [`Var`](crate::autodiff::Var)s by value (see the tape's memory
//! rules), computes its output eagerly and records its backward closure.

pub mod add;
mod batch_norm;
mod bn_core;
mod bn_fold;
mod bn_fused;
mod common;
pub mod conv2d;
pub mod dropout;
pub mod linear;
pub mod pool;
mod reduce;
mod unary;
pub mod weight_cache;

pub use add::add;
pub use batch_norm::{batch_norm2d, BatchNormParams, ChannelReducer, ChannelReducerGuard};
pub use bn_core::channel_reducer_installed;
pub use bn_fused::{
    batch_norm_add_relu, batch_norm_relu, conv_bn_eval, conv_bn_relu_maxpool_eval, ConvBn,
};
pub use common::Mode;
pub use conv2d::conv2d;
pub use dropout::dropout;
pub use linear::linear;
pub use pool::{global_avg_pool, max_pool2d};
pub use reduce::{flatten, mean, sum};
pub use unary::{relu, tanh};
