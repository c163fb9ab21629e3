//! Ranking: Spearman, block-bootstrap intervals, sparsification and AUSE.

use super::distributions::region_quantile;
use super::frame::Frame;
use crate::metrics;

/// Ranks 1..n, ties given their average rank.
fn ranks(x: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..x.len()).collect();
    idx.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            r[k] = avg;
        }
        i = j + 1;
    }
    r
}

/// Spearman's rank correlation (Pearson on average ranks); NaN for fewer than 2 points or a
/// constant input.
pub fn spearman(x: &[f64], y: &[f64]) -> f64 {
    assert_eq!(x.len(), y.len(), "spearman: lengths differ");
    let n = x.len();
    if n < 2 {
        return f64::NAN;
    }
    let (rx, ry) = (ranks(x), ranks(y));
    let m = (n as f64 + 1.0) / 2.0;
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in rx.iter().zip(&ry) {
        sxy += (a - m) * (b - m);
        sxx += (a - m) * (a - m);
        syy += (b - m) * (b - m);
    }
    sxy / (sxx * syy).sqrt()
}

/// Frames per block of [`spearman_interval`]: consecutive frames of a recording err alike, so
/// resampling single frames would overstate how much 200 test frames tell.
pub(crate) const BOOT_BLOCK: usize = 10;
/// Bootstrap draws of [`spearman_interval`].
pub(crate) const BOOT_DRAWS: usize = 1000;

/// 95 % interval of Spearman's ρ between `x` and `y` by a moving-block bootstrap: each draw
/// concatenates blocks of `block` consecutive frames starting anywhere (seeded, so repeatable)
/// up to the original length; the 2.5th and 97.5th percentiles of the draws' ρ. NaN bounds when
/// there are fewer frames than one block or no draw is defined.
pub fn spearman_interval(
    x: &[f64],
    y: &[f64],
    block: usize,
    draws: usize,
    seed: u64,
) -> (f64, f64) {
    assert_eq!(x.len(), y.len(), "spearman_interval: lengths differ");
    let (mut bx, mut by) = (Vec::with_capacity(x.len()), Vec::with_capacity(x.len()));
    block_bootstrap_interval(x.len(), block, draws, seed, |idx| {
        bx.clear();
        by.clear();
        bx.extend(idx.iter().map(|&i| x[i]));
        by.extend(idx.iter().map(|&i| y[i]));
        Some(spearman(&bx, &by)).filter(|r| r.is_finite())
    })
}

/// 95 % interval of a statistic of `n` frames in recording order by a moving-block bootstrap:
/// each draw concatenates blocks of `block` consecutive indices starting anywhere (seeded) up
/// to `n`, and `stat` is evaluated on them (`None`: undefined on that draw); the 2.5th and
/// 97.5th percentiles. NaN bounds for fewer frames than one block or no defined draw.
pub(crate) fn block_bootstrap_interval(
    n: usize,
    block: usize,
    draws: usize,
    seed: u64,
    mut stat: impl FnMut(&[usize]) -> Option<f64>,
) -> (f64, f64) {
    use rand::{Rng, SeedableRng};
    if block == 0 || n < block.max(2) || draws == 0 {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut idx = Vec::with_capacity(n);
    let mut v: Vec<f64> = (0..draws)
        .filter_map(|_| {
            idx.clear();
            while idx.len() < n {
                let s = rng.gen_range(0..=n - block);
                let take = block.min(n - idx.len());
                idx.extend(s..s + take);
            }
            stat(&idx)
        })
        .collect();
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((p * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)];
    (q(0.025), q(0.975))
}

/// 95 % intervals of the 6-D coverage at each of `levels` (`block_bootstrap_interval` with
/// `BOOT_BLOCK` and `BOOT_DRAWS`), regions as in `coverage`.
pub fn coverage_intervals(frames: &[Frame], levels: &[f64], dof: Option<f64>) -> Vec<(f64, f64)> {
    let d2: Vec<f64> = frames.iter().map(|f| f.mahalanobis().0).collect();
    levels
        .iter()
        .enumerate()
        .map(|(i, &p)| {
            let q = region_quantile(p, 6, dof);
            block_bootstrap_interval(d2.len(), BOOT_BLOCK, BOOT_DRAWS, 10 + i as u64, |idx| {
                Some(idx.iter().filter(|&&j| d2[j] <= q).count() as f64 / idx.len() as f64)
            })
        })
        .collect()
}

/// The kept fractions of the sparsification curves: 100 %, 90 %, … 10 %.
pub const KEPT: [f64; 10] = [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1];

/// Sparsification: for each kept fraction, the median error of the `⌈fraction·n⌉` frames with the
/// smallest `unc` (ties broken by frame order), and the same with frames ordered by `err`
/// itself (the oracle). Returns (curve, oracle).
pub fn sparsification(unc: &[f64], err: &[f64], kept: &[f64]) -> (Vec<f64>, Vec<f64>) {
    assert_eq!(unc.len(), err.len(), "sparsification: lengths differ");
    let curve = |key: &[f64]| -> Vec<f64> {
        let mut idx: Vec<usize> = (0..key.len()).collect();
        idx.sort_by(|&a, &b| key[a].total_cmp(&key[b]));
        kept.iter()
            .map(|&f| {
                let m = ((f * key.len() as f64).ceil() as usize).clamp(1, key.len().max(1));
                let mut e: Vec<f64> = idx.iter().take(m).map(|&i| err[i]).collect();
                if e.is_empty() {
                    f64::NAN
                } else {
                    metrics::median(&mut e)
                }
            })
            .collect()
    };
    (curve(unc), curve(err))
}

/// Area between a sparsification curve and its oracle over the removed fraction `1 − kept`
/// (trapezoids; same units as the error). 0 is a perfect ranking.
pub fn ause(curve: &[f64], oracle: &[f64], kept: &[f64]) -> f64 {
    let gap: Vec<f64> = curve.iter().zip(oracle).map(|(c, o)| c - o).collect();
    (1..kept.len())
        .map(|i| 0.5 * (gap[i] + gap[i - 1]) * (kept[i - 1] - kept[i]).abs())
        .sum()
}
