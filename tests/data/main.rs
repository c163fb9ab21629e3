//! Data: 7-Scenes loading, the loader, synthetic scenes and image transforms.
//!
//! One test binary for the area (each binary costs a link); the files are its modules.

#[path = "../common/mod.rs"]
mod common;

mod data_jpeg;
mod data_layouts;
mod data_loader;
mod data_sevenscenes;
mod data_synth;
mod data_transform;
