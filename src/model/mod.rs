//! Networks: torchvision-compatible ResNets and the PoseNet head.

pub mod init;
pub mod posenet;
pub mod resnet;

pub use init::Init;
pub use posenet::{Activation, PoseNet, PoseNetConfig};
pub use resnet::{Arch, BasicBlock, ResNet};
