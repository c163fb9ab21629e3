//! Running the network: configuration, the trainer and its epoch loop, checkpointing, restoring
//! a trained run, batch inference, `predict` and `export`, data-parallel ranks (MPI), the run
//! folder's lock, the non-finite guard, and `bench`.
//!
//! Above the domain and [`crate::uncertainty`] layers; [`crate::report`] and the command line
//! sit above it. Its functions fail with [`RunError`].

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod dist;
pub mod epoch;
pub mod error;
pub mod export;
pub mod guard;
pub mod infer;
pub mod lock;
pub mod metrics_file;
pub mod precision;
pub mod predict;
pub mod restore;
pub mod trainer;

pub use config::{RunOptions, TrainConfig};
pub use error::RunError;
pub use export::{export, ExportFormat};
pub use infer::update_network;
pub use metrics_file::EpochMetrics;
pub use precision::Precision;
pub use predict::{predict_json, predict_split_json};
pub use restore::{restore, Restored};
pub use trainer::Trainer;
