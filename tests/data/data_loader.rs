//! The batching loader: determinism, coverage, caching and error propagation.

use crate::common::data::*;
use crate::common::scratch::Scratch;
use lieposenet::data::transform::load_tensor;
use lieposenet::data::{load_split, ColorJitter, Loader, LoaderConfig, Split, TransformConfig};

fn small_cfg(batch: usize) -> LoaderConfig {
    LoaderConfig {
        batch_size: batch,
        shuffle: true,
        seed: 42,
        drop_last: false,
        prefetch: 2,
        transform: TransformConfig {
            resize: Some(6),
            ..TransformConfig::default()
        },
    }
}

/// `small_cfg` without shuffling: batches in sample order.
fn in_order_cfg(batch: usize) -> LoaderConfig {
    LoaderConfig {
        shuffle: false,
        ..small_cfg(batch)
    }
}

fn scene(name: &str, frames: u32) -> (Scratch, Vec<lieposenet::data::Sample>) {
    let s = Scratch::new(name);
    write_scene(s.root(), &[(1, frames)], &[1], &[1], 12, 9);
    let samples = load_split(s.root(), &[], Split::Train).unwrap();
    (s, samples)
}

fn collect(l: &Loader, epoch: usize) -> Vec<lieposenet::data::Batch> {
    l.epoch(epoch).map(|b| b.unwrap()).collect()
}

#[test]
fn batches_cover_the_split_and_match_direct_transform() {
    let (_s, samples) = scene("ld-cover", 11);
    let l = Loader::new(samples.clone(), small_cfg(4));
    assert_eq!(l.num_batches(), 3);
    let batches = collect(&l, 0);
    assert_eq!(
        batches.iter().map(|b| b.n).collect::<Vec<_>>(),
        vec![4, 4, 3]
    );
    let mut seen: Vec<usize> = batches.iter().flat_map(|b| b.indices.clone()).collect();
    seen.sort();
    assert_eq!(seen, (0..11).collect::<Vec<_>>());
    for b in &batches {
        assert_eq!((b.h, b.w), (6, 8));
        assert_eq!(b.images.len(), b.n * 3 * 6 * 8);
        for (j, &i) in b.indices.iter().enumerate() {
            assert_eq!(b.poses[j], samples[i].pose);
            let (t, _, _) = load_tensor(&samples[i].image, &l.config().transform).unwrap();
            assert_eq!(&b.images[j * 144..(j + 1) * 144], &t[..]);
        }
    }
}

#[test]
fn shuffling_is_deterministic_per_seed_and_epoch() {
    let (_s, samples) = scene("ld-det", 10);
    let a = Loader::new(samples.clone(), small_cfg(3));
    let b = Loader::new(samples.clone(), small_cfg(3));
    let ia: Vec<Vec<usize>> = collect(&a, 3).into_iter().map(|x| x.indices).collect();
    let ib: Vec<Vec<usize>> = collect(&b, 3).into_iter().map(|x| x.indices).collect();
    assert_eq!(ia, ib);
    assert_eq!(a.order(3), b.order(3));
    assert_ne!(a.order(3), a.order(4));
    let c = Loader::new(
        samples.clone(),
        LoaderConfig {
            seed: 43,
            ..small_cfg(3)
        },
    );
    assert_ne!(a.order(3), c.order(3));
    let plain = Loader::new(samples, in_order_cfg(3));
    assert_eq!(plain.order(5), (0..10).collect::<Vec<_>>());
    // The images too, not only the indices.
    let xa: Vec<f32> = collect(&a, 1).into_iter().flat_map(|x| x.images).collect();
    let xb: Vec<f32> = collect(&b, 1).into_iter().flat_map(|x| x.images).collect();
    assert_eq!(xa, xb);
}

#[test]
fn drop_last() {
    let (_s, samples) = scene("ld-drop", 10);
    let l = Loader::new(
        samples,
        LoaderConfig {
            drop_last: true,
            ..small_cfg(4)
        },
    );
    assert_eq!(l.num_batches(), 2);
    let b = collect(&l, 0);
    assert_eq!(b.len(), 2);
    assert!(b.iter().all(|x| x.n == 4));
}

#[test]
fn cache_gives_identical_batches() {
    let (_s, samples) = scene("ld-cache", 9);
    let jit = TransformConfig {
        resize: Some(6),
        jitter: Some(ColorJitter {
            hue: 0.05,
            ..ColorJitter::default()
        }),
        seed: 5,
        ..TransformConfig::default()
    };
    let cfg = LoaderConfig {
        transform: jit,
        ..small_cfg(4)
    };
    let plain = Loader::new(samples.clone(), cfg);
    let mut cached = Loader::new(samples, cfg);
    cached.cache_in_memory().unwrap();
    assert!(cached.is_cached());
    for epoch in 0..2 {
        let a = collect(&plain, epoch);
        let b = collect(&cached, epoch);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.indices, y.indices);
            assert_eq!(x.images, y.images);
        }
    }
    // Jitter changes with the epoch for the same sample.
    let e0 = plain.batch_of(&[2], 0).unwrap();
    let e1 = plain.batch_of(&[2], 1).unwrap();
    assert_ne!(e0.images, e1.images);
    assert_eq!(e0.images, plain.batch_of(&[2], 0).unwrap().images);
}

#[test]
fn decode_error_is_an_err_item_naming_the_file() {
    let (s, samples) = scene("ld-err", 8);
    let bad = s.root().join("seq-01/frame-000005.color.png");
    std::fs::write(&bad, b"\x89PNG\r\n\x1a\ngarbage").unwrap();
    let l = Loader::new(samples, in_order_cfg(2));
    let items: Vec<_> = l.epoch(0).collect();
    // Batches [0,1], [2,3] succeed; [4,5] fails and ends the epoch.
    assert_eq!(items.len(), 3);
    assert!(items[0].is_ok() && items[1].is_ok());
    let e = items[2].as_ref().unwrap_err();
    assert_eq!(e.path, bad);
    // The cache refuses too.
    let mut l2 = Loader::new(l.samples().to_vec(), small_cfg(2));
    assert_eq!(l2.cache_in_memory().unwrap_err().path, bad);
}

#[test]
fn mixed_image_sizes_are_an_error() {
    let s = Scratch::new("ld-sizes");
    write_scene(s.root(), &[(1, 3)], &[1], &[1], 12, 9);
    write_frame(&s.root().join("seq-01"), 1, 1, 9, 12); // portrait: resizes to 6×8
    let samples = load_split(s.root(), &[], Split::Train).unwrap();
    let l = Loader::new(samples, in_order_cfg(3));
    let items: Vec<_> = l.epoch(0).collect();
    assert_eq!(items.len(), 1);
    let e = items[0].as_ref().unwrap_err();
    assert!(e.path.ends_with("frame-000001.color.png"), "{e}");
}

#[test]
fn dropping_an_epoch_early_does_not_hang() {
    let (_s, samples) = scene("ld-early", 20);
    let l = Loader::new(
        samples,
        LoaderConfig {
            prefetch: 1,
            ..small_cfg(2)
        },
    );
    let mut it = l.epoch(0);
    assert!(it.next().unwrap().is_ok());
    drop(it); // joins the producer, which must notice the closed channel
    let it = l.epoch(1);
    assert_eq!(it.count(), 10);
}

#[test]
fn empty_loader_yields_nothing() {
    let l = Loader::new(Vec::new(), small_cfg(4));
    assert_eq!(l.num_batches(), 0);
    assert_eq!(l.epoch(0).count(), 0);
}
