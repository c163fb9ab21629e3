//! Networks: torchvision-compatible ResNets and the PoseNet head.

pub mod posenet;
pub mod resnet;

pub use posenet::{Activation, PoseNet, PoseNetConfig};
pub use resnet::{Arch, BasicBlock, ResNet};
