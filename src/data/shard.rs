//! How items are split between the ranks of a data-parallel run.

/// Positions `start..end` of rank `rank`'s shard of `m` items split over `size` ranks:
/// `⌊r·m/R⌋ .. ⌊(r+1)·m/R⌋`, contiguous, sizes differing by at most one.
pub fn shard_range(m: usize, rank: usize, size: usize) -> std::ops::Range<usize> {
    (rank * m / size)..((rank + 1) * m / size)
}
