//! Items every op shares, kept out of `ops/mod.rs` so that no op imports its parent module.

/// Training or evaluation behaviour of batch-norm and dropout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Train,
    Eval,
}

/// Below this many elements, elementwise loops stay on one thread (rayon overhead dominates).
pub(crate) const PAR_MIN: usize = 1 << 15;
