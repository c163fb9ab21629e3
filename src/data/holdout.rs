//! The calibration hold-out: runs of consecutive training frames kept out of training.

use super::sample::Sample;
use std::collections::BTreeMap;

/// Held-out blocks per sequence of runs that did not record theirs: the whole share at its end.
pub const HOLDOUT_BLOCKS_LEGACY: usize = 1;
/// Held-out blocks per sequence of new runs. A sequence's last fifth is where a hand-held scan
/// wanders furthest from the rest: on the built-in scene its frames lie a median 0.10 m / 2.9°
/// from the nearest kept frame, while the test recordings' lie 0.08 m / 1.8° from it. The tails
/// of two halves sit 0.08 m / 2.5° away, closer to what the test split asks, so a scale fitted
/// there transfers to it.
pub const HOLDOUT_BLOCKS: usize = 2;

/// Splits the training samples into (train, held out). Each (scene, sequence) is cut into
/// `blocks` equal runs of consecutive frames, and the last frames of every run are held out,
/// `frac` of the sequence in all (rounded up, never the whole sequence). `blocks = 1` holds out
/// the sequence's end. Order within each part is kept.
pub fn holdout_split(
    samples: Vec<Sample>,
    frac: f64,
    blocks: usize,
) -> Result<(Vec<Sample>, Vec<Sample>), HoldoutError> {
    if !(0.0..1.0).contains(&frac) {
        return Err(HoldoutError::Share(frac));
    }
    if blocks == 0 {
        return Err(HoldoutError::NoBlocks);
    }
    if frac == 0.0 {
        return Ok((samples, Vec::new()));
    }
    let mut frames: BTreeMap<(String, u32), Vec<u32>> = BTreeMap::new();
    for s in &samples {
        frames
            .entry((s.scene.clone(), s.seq))
            .or_default()
            .push(s.frame);
    }
    // Held-out frame numbers of each sequence.
    let held_of: BTreeMap<(String, u32), std::collections::BTreeSet<u32>> = frames
        .into_iter()
        .map(|(k, mut f)| {
            f.sort_unstable();
            let n = f.len();
            // Never the whole sequence: a one-frame sequence stays in training.
            let n_held = ((n as f64 * frac).ceil() as usize).min(n - 1);
            let b = blocks.min(n_held.max(1));
            let mut held = std::collections::BTreeSet::new();
            for j in 0..b {
                // Run j is positions [j n / b, (j+1) n / b); its share of n_held ends it.
                let end = (j + 1) * n / b;
                let h = (j + 1) * n_held / b - j * n_held / b;
                held.extend(f[end - h..end].iter().copied());
            }
            (k, held)
        })
        .collect();
    let (held, train): (Vec<Sample>, Vec<Sample>) = samples
        .into_iter()
        .partition(|s| held_of[&(s.scene.clone(), s.seq)].contains(&s.frame));
    Ok((train, held))
}

/// A recording: (scene, sequence).
pub type Recording = (String, u32);

/// The training recordings dealt into `k` folds for calibration from held-out recordings:
/// each scene's recordings, in order, go to folds 0, 1, …, k−1, 0, … so every fold holds
/// some of every scene. Each scene needs at least `k` recordings, so that every fold model has
/// seen the scene.
pub fn recording_folds(samples: &[Sample], k: usize) -> Result<Vec<Vec<Recording>>, HoldoutError> {
    if k < 2 {
        return Err(HoldoutError::Folds(k));
    }
    let mut by_scene: BTreeMap<&str, std::collections::BTreeSet<u32>> = BTreeMap::new();
    for s in samples {
        by_scene.entry(&s.scene).or_default().insert(s.seq);
    }
    let mut folds = vec![Vec::new(); k];
    for (scene, seqs) in by_scene {
        if seqs.len() < k {
            return Err(HoldoutError::FewRecordings {
                scene: scene.to_string(),
                have: seqs.len(),
                k,
            });
        }
        for (i, seq) in seqs.into_iter().enumerate() {
            folds[i % k].push((scene.to_string(), seq));
        }
    }
    Ok(folds)
}

/// A hold-out that cannot be cut.
#[derive(Debug, thiserror::Error)]
pub enum HoldoutError {
    #[error("the calibration hold-out must be in [0, 1) (got {0})")]
    Share(f64),
    #[error("the calibration hold-out needs at least one block per sequence (--holdout-blocks 0)")]
    NoBlocks,
    #[error("calibration from held-out recordings needs at least 2 folds (got {0})")]
    Folds(usize),
    #[error("scene {scene} has {have} training recording(s), fewer than the {k} folds: every fold must keep some of each scene")]
    FewRecordings {
        scene: String,
        have: usize,
        k: usize,
    },
}
