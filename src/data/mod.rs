//! Data: the 7-Scenes reader, image transforms, the batching loader and the synthetic scene
//! renderer.
//!
//! ```text
//! load_split(root, scenes, split) -> Vec<Sample>      (paths + poses, sorted scene/seq/frame)
//! Loader::new(samples, cfg).epoch(e)  -> Result<Batch> (decode, resize, normalise, in parallel,
//!                                                       prefetched in a background thread)
//! synth::render_scene(out, &SynthConfig)              (writes a scene in the 7-Scenes layout)
//! ```
//! Every function that reads user data returns a [`DataError`] naming the file (and line) at fault.

mod error;
pub mod holdout;
pub mod jpeg;
mod limits;
pub mod loader;
pub mod pose_txt;
pub mod sevenscenes;
mod shard;
pub mod synth;
pub mod transform;

pub use error::DataError;
pub use holdout::{holdout_split, HoldoutError, HOLDOUT_BLOCKS, HOLDOUT_BLOCKS_LEGACY};
pub use loader::{Batch, Loader, LoaderConfig};
pub use pose_txt::{parse_pose_text, read_pose_file};
pub use sevenscenes::{load_split, parse_split_text, read_split_file, Sample, Split};
pub use shard::shard_range;
pub use synth::{render_scene, render_scene_once, SynthConfig, SynthSummary};
pub use transform::{ColorJitter, TransformConfig};
