//! Data: the scene readers (7-Scenes, Cambridge Landmarks, COLMAP), image transforms, the
//! batching loader and the synthetic scene renderer.
//!
//! ```text
//! load_split(root, scenes, split) -> Vec<Sample>      (paths + poses, sorted scene/seq/frame;
//!                                                      layout detected, see `layout`)
//! Loader::new(samples, cfg).epoch(e)  -> Result<Batch> (decode, resize, normalise, in parallel,
//!                                                       prefetched in a background thread)
//! synth::render_scene(out, &SynthConfig)              (writes a scene in the 7-Scenes layout)
//! ```
//! Every function that reads user data returns a [`DataError`] naming the file (and line) at fault.

pub mod cambridge;
pub mod colmap;
pub(crate) mod convention;
mod error;
pub mod holdout;
pub mod jpeg;
pub mod layout;
mod limits;
pub mod loader;
pub mod pose_txt;
pub(crate) mod sample;
pub mod sevenscenes;
mod shard;
pub mod synth;
pub mod transform;

pub use error::DataError;
pub use holdout::{
    holdout_split, recording_folds, HoldoutError, Recording, HOLDOUT_BLOCKS, HOLDOUT_BLOCKS_LEGACY,
};
pub use layout::{find_scenes, load_split, load_split_with, DataFormat, Layout, SceneDir};
pub use loader::{Batch, Loader, LoaderConfig};
pub use pose_txt::{parse_pose_text, read_pose_file};
pub use sample::{Sample, Split};
pub use sevenscenes::{parse_split_text, read_split_file};
pub use shard::shard_range;
pub use synth::{
    render_scene, render_scene_as, render_scene_once, SynthConfig, SynthOutput, SynthSummary,
};
pub use transform::{ColorJitter, TransformConfig};
