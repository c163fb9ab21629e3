//! Which build of the forward and backward-data transforms runs: 16 tiles at once
//! (`simd512`) or 8; and of backward-weight's input transform: 16 channels at once or 8. Apart from `mod.rs`, so that the cost model can ask it too.

use crate::micro::Isa;
use std::sync::atomic::{AtomicBool, Ordering};

/// Whether the forward and backward-data transforms run on 16 tiles at once (`simd512`): on
/// the AVX-512 path of a CPU with AVX-512F, VL and DQ (`Isa::Avx512` itself asks only for
/// AVX-512F; every AVX-512 CPU we target has all three). Elsewhere they run on 8.
#[cfg(target_arch = "x86_64")]
pub(crate) fn wide_input(isa: Isa) -> bool {
    // The transforms ask it only where `simd_for(isa)` holds (inside `isa_dispatch!`); on
    // the AVX-512 path that is every call outside the unit tests' scalar runs.
    matches!(isa, Isa::Avx512)
        && !NARROW.load(Ordering::Relaxed)
        && is_x86_feature_detected!("avx512vl")
        && is_x86_feature_detected!("avx512dq")
}

#[cfg(not(target_arch = "x86_64"))]
pub(crate) fn wide_input(_isa: Isa) -> bool {
    false
}

/// Set by [`force_narrow_transforms`].
static NARROW: AtomicBool = AtomicBool::new(false);

/// Runs the forward and backward-data transforms on 8 tiles at once even on the AVX-512 path
/// (the same bits), so that `benches/winograd_lanes.rs` can time both builds call by call in
/// one process. Process-wide; not for other use.
#[doc(hidden)]
pub fn force_narrow_transforms(on: bool) {
    NARROW.store(on, Ordering::Relaxed);
}
