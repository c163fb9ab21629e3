//! The one cached large buffer (`U` or `dU`) shared by the Winograd calls.

use std::sync::Mutex;

/// The one cached large buffer (`U` or `dU`): the page faults of a fresh 17–38 MB allocation
/// per call measured as a large share of the weight transform. Holds at most one layer's
/// buffer (the largest seen); a call that finds it taken (concurrent convolutions) allocates.
static SCRATCH: Mutex<Vec<f32>> = Mutex::new(Vec::new());

/// Buffers up to this many floats (12 MiB) stay cached ...
const SCRATCH_KEEP_MAX: usize = 3 << 20;
/// ... and from this many (32 MiB, the training process's mmap threshold: `src/memory.rs`) on.
/// Between the two, a freed buffer stays in the allocator's heap, which hands it out again
/// without page faults, while a cached one is pinned through the step's memory peak. Measured
/// (`lieposenet bench`, Xeon model 167): caching layer 4's 16.8 MB U at 128×171 held the peak
/// RSS 7–10 MB higher (794 against 784 MB on one thread), for a memset of each fresh buffer
/// (training within noise); at 256×341, whose layer-4 U (38 MB) is mapped afresh per call, not
/// caching raised the peak by 9–32 MB, and freeing its layer-3 U (9.4 MB: a lower bound of
/// 8 MiB) by 5 MB.
const MMAP_FLOATS: usize = 8 << 20;

/// A buffer of at least `n` floats, contents unspecified (stale or zero).
pub(super) fn take_scratch(n: usize) -> Vec<f32> {
    let mut v = std::mem::take(&mut *SCRATCH.lock().unwrap_or_else(|e| e.into_inner()));
    if v.len() < n {
        v.resize(n, 0.0);
    }
    v
}

/// Frees the cached buffer (inference, which prepares its weights once, has no use for it;
/// the next training call allocates it again).
pub fn release_scratch() {
    drop(std::mem::take(
        &mut *SCRATCH.lock().unwrap_or_else(|e| e.into_inner()),
    ));
}

/// Returns a buffer to the cache, keeping the larger of it and what the cache holds (sizes
/// between [`SCRATCH_KEEP_MAX`] and [`MMAP_FLOATS`] are freed instead).
pub(super) fn give_scratch(v: Vec<f32>) {
    if (SCRATCH_KEEP_MAX + 1..MMAP_FLOATS).contains(&v.len()) {
        return;
    }
    let mut g = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
    if v.len() > g.len() {
        *g = v;
    }
}
