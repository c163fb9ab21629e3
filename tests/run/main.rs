//! Runs end to end: the command line, training (release mode), the room-scan learning check,
//! reports and the uncertainty metrics.
//!
//! One test binary for the area (each binary costs a link); the files are its modules.

#[path = "../common/mod.rs"]
mod common;

mod cli;
mod e2e_bf16;
mod e2e_folds;
mod e2e_layouts;
mod e2e_train;
mod layout;
mod learns_scan;
mod report;
mod scratch_sweep;
mod uncertainty;
mod uncertainty_folds;
mod uncertainty_image;
