//! Batching with background prefetch.
//!
//! `Loader::epoch(e)` starts one producer thread for the epoch. It decodes and resizes each
//! batch's images in parallel (rayon's global pool), normalises them into one `[B,3,H,W]` buffer
//! and pushes the batch into a bounded channel (`prefetch` batches deep), so while the training
//! step runs the next batches are already being prepared. A decode error is delivered as an
//! `Err` item in its place and ends the epoch; the iterator never panics or blocks forever.
//!
//! With [`Loader::cache_in_memory`] the resized 8-bit images are kept after the first decode, and
//! later epochs only normalise (and jitter) them.

use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use image::RgbImage;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rayon::prelude::*;

use super::error::DataError;
use super::sample::Sample;
use super::transform::{finish_into, load_resized_with, TransformConfig};
use crate::Pose;

/// One batch of network inputs and targets.
#[derive(Clone, Debug)]
pub struct Batch {
    /// `[n, 3, h, w]`, ImageNet-normalised, row-major.
    pub images: Vec<f32>,
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub poses: Vec<Pose>,
    /// Positions of these samples in the loader's sample list.
    pub indices: Vec<usize>,
    /// Samples in the global batch this one is a shard of (`n` when the loader is not sharded,
    /// see [`Loader::shard`]).
    pub global_n: usize,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoaderConfig {
    pub batch_size: usize,
    /// Shuffle each epoch with a permutation drawn from (seed, epoch).
    pub shuffle: bool,
    pub seed: u64,
    /// Drop a last batch smaller than `batch_size`.
    pub drop_last: bool,
    /// Batches prepared ahead of the consumer (the channel bound).
    pub prefetch: usize,
    pub transform: TransformConfig,
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            batch_size: 64,
            shuffle: true,
            seed: 0,
            drop_last: false,
            prefetch: 2,
            transform: TransformConfig::default(),
        }
    }
}

pub struct Loader {
    samples: Arc<Vec<Sample>>,
    cfg: LoaderConfig,
    cache: Option<Arc<Vec<RgbImage>>>,
    /// (rank, ranks): each batch is this rank's shard of the global batch.
    shard: (usize, usize),
}

impl Loader {
    pub fn new(samples: Vec<Sample>, cfg: LoaderConfig) -> Loader {
        assert!(cfg.batch_size > 0, "batch_size must be positive");
        Loader {
            samples: Arc::new(samples),
            cfg,
            cache: None,
            shard: (0, 1),
        }
    }

    /// Data-parallel sharding: each batch of [`Loader::epoch`] becomes rank `rank`'s part of
    /// the global batch of `batch_size` (positions [`super::shard_range`]), and a final batch
    /// smaller than `ranks` is dropped.
    pub fn shard(&mut self, rank: usize, ranks: usize) {
        assert!(rank < ranks, "shard: rank {rank} of {ranks}");
        self.shard = (rank, ranks);
    }

    pub fn samples(&self) -> &[Sample] {
        &self.samples
    }

    pub fn config(&self) -> &LoaderConfig {
        &self.cfg
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Batches per epoch.
    pub fn num_batches(&self) -> usize {
        let (n, b) = (self.samples.len(), self.cfg.batch_size);
        // Sharded, a final batch smaller than the rank count is dropped too.
        let ranks = self.shard.1;
        if self.cfg.drop_last || (ranks > 1 && n % b != 0 && n % b < ranks) {
            n / b
        } else {
            n.div_ceil(b)
        }
    }

    /// Decodes and resizes every image once (in parallel) and keeps them as 8-bit RGB; memory is
    /// `3·h·w` bytes per image (262 kB at 341×256, 58 kB at 160×120). Fails on the first image
    /// that cannot be decoded or whose size differs from the first image's.
    pub fn cache_in_memory(&mut self) -> Result<(), DataError> {
        let (size, dct) = (self.cfg.transform.resize, self.cfg.transform.dct_scaling);
        let imgs: Vec<RgbImage> = self
            .samples
            .par_iter()
            .map(|s| load_resized_with(&s.image, size, dct))
            .collect::<Result<_, _>>()?;
        if let Some(first) = imgs.first() {
            for (img, s) in imgs.iter().zip(self.samples.iter()) {
                check_same_size(first.dimensions(), img.dimensions(), s)?;
            }
        }
        self.cache = Some(Arc::new(imgs));
        Ok(())
    }

    pub fn is_cached(&self) -> bool {
        self.cache.is_some()
    }

    /// Sample order for an epoch: identity without shuffling, otherwise a permutation that depends
    /// only on (seed, epoch).
    pub fn order(&self, epoch: usize) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..self.samples.len()).collect();
        if self.cfg.shuffle {
            let mut rng = rand::rngs::StdRng::seed_from_u64(
                self.cfg.seed ^ (epoch as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
            );
            idx.shuffle(&mut rng);
        }
        idx
    }

    /// The batches of one epoch, prepared in the background.
    pub fn epoch(&self, epoch: usize) -> EpochIter {
        self.epoch_from(epoch, 0)
    }

    /// The batches of one epoch from batch `start` on (resuming mid-epoch): the same batches,
    /// in the same order, as the tail of [`Loader::epoch`]; the skipped ones are never decoded.
    pub fn epoch_from(&self, epoch: usize, start: usize) -> EpochIter {
        let order = self.order(epoch);
        let b = self.cfg.batch_size;
        let mut chunks: Vec<Vec<usize>> = order.chunks(b).map(|c| c.to_vec()).collect();
        let (rank, ranks) = self.shard;
        if (self.cfg.drop_last && chunks.last().is_some_and(|c| c.len() < b))
            || chunks.last().is_some_and(|c| c.len() < ranks)
        {
            chunks.pop();
        }
        chunks.drain(..start.min(chunks.len()));
        let chunks: Vec<(Vec<usize>, usize)> = chunks
            .into_iter()
            .map(|c| {
                let m = c.len();
                (c[super::shard::shard_range(m, rank, ranks)].to_vec(), m)
            })
            .collect();
        let expected = chunks.len();
        let (tx, rx) = sync_channel(self.cfg.prefetch.max(1));
        let samples = Arc::clone(&self.samples);
        let cache = self.cache.clone();
        let tcfg = self.cfg.transform;
        let handle = std::thread::Builder::new()
            .name("lieposenet-loader".into())
            .spawn(move || {
                let mut dims = None;
                for (idx, global_n) in chunks {
                    let r = make_batch(
                        &samples,
                        cache.as_deref(),
                        &idx,
                        &tcfg,
                        epoch as u64,
                        &mut dims,
                    )
                    .map(|b| Batch { global_n, ..b });
                    let failed = r.is_err();
                    // A send error means the consumer dropped the iterator: stop quietly.
                    if tx.send(r).is_err() || failed {
                        return;
                    }
                }
            })
            .expect("spawn loader thread");
        EpochIter {
            rx: Some(rx),
            handle: Some(handle),
            expected,
            received: 0,
            done: false,
        }
    }

    /// One batch from explicit sample indices, on the calling thread (evaluation, tests).
    pub fn batch_of(&self, indices: &[usize], epoch: usize) -> Result<Batch, DataError> {
        make_batch(
            &self.samples,
            self.cache.as_deref(),
            indices,
            &self.cfg.transform,
            epoch as u64,
            &mut None,
        )
    }
}

fn check_same_size(first: (u32, u32), this: (u32, u32), s: &Sample) -> Result<(), DataError> {
    if first != this {
        return Err(DataError::new(
            &s.image,
            format!(
                "image is {}×{} after resizing, but the batch's images are {}×{}; all images must share one size",
                this.0, this.1, first.0, first.1
            ),
        ));
    }
    Ok(())
}

fn make_batch(
    samples: &[Sample],
    cache: Option<&Vec<RgbImage>>,
    idx: &[usize],
    tcfg: &TransformConfig,
    epoch: u64,
    dims: &mut Option<(u32, u32)>,
) -> Result<Batch, DataError> {
    // Decode (or fetch) and normalise each image in parallel into its own buffer; then one copy
    // into the batch tensor. The per-image tensor is small next to the decode.
    let per: Vec<(Vec<f32>, (u32, u32))> = idx
        .par_iter()
        .map(|&i| {
            let owned;
            let img: &RgbImage = match cache {
                Some(c) => &c[i],
                None => {
                    owned = load_resized_with(&samples[i].image, tcfg.resize, tcfg.dct_scaling)?;
                    &owned
                }
            };
            let mut t = vec![0.0f32; 3 * img.width() as usize * img.height() as usize];
            finish_into(img, tcfg, epoch, i as u64, &mut t);
            Ok((t, img.dimensions()))
        })
        .collect::<Result<_, DataError>>()?;
    let first = *dims.get_or_insert(per[0].1);
    for ((_, d), &i) in per.iter().zip(idx) {
        check_same_size(first, *d, &samples[i])?;
    }
    let (w, h) = (first.0 as usize, first.1 as usize);
    let mut images = Vec::with_capacity(idx.len() * 3 * h * w);
    for (t, _) in &per {
        images.extend_from_slice(t);
    }
    Ok(Batch {
        images,
        n: idx.len(),
        h,
        w,
        poses: idx.iter().map(|&i| samples[i].pose).collect(),
        indices: idx.to_vec(),
        global_n: idx.len(),
    })
}

/// Iterator over one epoch's batches. Dropping it early stops the producer after its current
/// batch.
pub struct EpochIter {
    rx: Option<Receiver<Result<Batch, DataError>>>,
    handle: Option<JoinHandle<()>>,
    expected: usize,
    received: usize,
    done: bool,
}

impl EpochIter {
    /// Batches this epoch will yield if nothing fails.
    pub fn expected(&self) -> usize {
        self.expected
    }
}

impl Iterator for EpochIter {
    type Item = Result<Batch, DataError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        // On a rayon worker, waiting also runs the loader's decode jobs (see `pool`).
        match crate::pool::recv(self.rx.as_ref().expect("receiver present until drop")) {
            Ok(item) => {
                self.received += 1;
                if item.is_err() || self.received == self.expected {
                    self.done = true;
                }
                Some(item)
            }
            Err(_) => {
                self.done = true;
                if self.received < self.expected {
                    // The producer died (a panic in a decoder); say so rather than end early.
                    Some(Err(DataError::new(
                        std::path::Path::new("<loader>"),
                        format!(
                            "loader thread stopped after {} of {} batches",
                            self.received, self.expected
                        ),
                    )))
                } else {
                    None
                }
            }
        }
    }
}

impl Drop for EpochIter {
    fn drop(&mut self) {
        // Close the channel first so a producer blocked on `send` wakes up and exits.
        drop(self.rx.take());
        if let Some(h) = self.handle.take() {
            let _ = crate::pool::join(h);
        }
    }
}
