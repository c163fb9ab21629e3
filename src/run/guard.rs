//! Guards of the training loop: no non-finite number reaches the weights, and the state needed
//! to stop and resume in the middle of an epoch.
//!
//! - [`NonFinite`]: the error a training step returns, before touching any parameter or the
//!   optimiser, when the network's outputs, the loss, or any gradient is NaN or infinite. The
//!   loop either stops, naming the epoch, the step and the batch's frames, or (with
//!   `--skip-nonfinite`) skips the batch and counts it.
//! - [`EpochProgress`]: how far the current epoch got (batches done, running loss sums, skipped
//!   batches, and a fingerprint of the epoch's shuffle), stored in mid-epoch checkpoints.
//! - [`trace`]: one-line phase markers on stderr when `LIEPOSENET_TRACE` is set, used by the
//!   kill tests to aim a SIGKILL at a step, a checkpoint write or an evaluation.

use serde::{Deserialize, Serialize};
use std::fmt;

/// A NaN or infinity in `what` (e.g. `the loss value`, `the gradient of layer1.0.conv1.weight`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NonFinite {
    pub what: String,
}

impl fmt::Display for NonFinite {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} is not finite (NaN or infinity)", self.what)
    }
}

impl std::error::Error for NonFinite {}

/// `Err(NonFinite)` naming `what` and the first bad entry if any value is NaN or infinite.
pub(crate) fn check_finite(what: impl FnOnce() -> String, values: &[f32]) -> Result<(), NonFinite> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(NonFinite {
            what: format!("{} (entry {i} = {})", what(), values[i]),
        }),
    }
}

/// The position inside an epoch that a mid-epoch checkpoint records.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochProgress {
    /// Epoch in progress, 0-based (the checkpoint's `epoch` counts completed ones, so equal).
    pub epoch: usize,
    /// Batches of this epoch already consumed (trained on or skipped).
    pub step: usize,
    /// Σ batch loss × batch size over trained batches, as f64 bits (exact through JSON).
    pub loss_sum_bits: u64,
    /// Images trained on (skipped batches excluded).
    pub images: usize,
    /// Batches skipped for non-finite numbers.
    pub skipped: usize,
    /// Training seconds spent in this epoch before the checkpoint.
    pub seconds: f64,
    /// FNV-1a hash of the epoch's sample order: the shuffle is a pure function of (seed, epoch),
    /// and resuming checks that it regenerates the same order.
    pub order_fingerprint: u64,
}

impl EpochProgress {
    pub fn start(epoch: usize, order: &[usize]) -> EpochProgress {
        EpochProgress {
            epoch,
            step: 0,
            loss_sum_bits: 0f64.to_bits(),
            images: 0,
            skipped: 0,
            seconds: 0.0,
            order_fingerprint: fingerprint(order),
        }
    }

    pub fn loss_sum(&self) -> f64 {
        f64::from_bits(self.loss_sum_bits)
    }

    pub fn add_loss(&mut self, batch_loss: f64, n: usize) {
        self.loss_sum_bits = (self.loss_sum() + batch_loss * n as f64).to_bits();
        self.images += n;
    }
}

/// FNV-1a over the indices as little-endian u64.
pub(crate) fn fingerprint(order: &[usize]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &i in order {
        for b in (i as u64).to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    h
}

/// The fault tests' trace points (in `crate::trace`, so lower layers can mark theirs too).
pub use crate::trace::trace;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_finite_names_the_first_bad_entry() {
        assert!(check_finite(|| "x".into(), &[0.0, 1.0, -3.4e38]).is_ok());
        let e = check_finite(
            || "the gradient of fc.bias".into(),
            &[1.0, f32::NAN, f32::INFINITY],
        )
        .unwrap_err();
        assert_eq!(
            e.to_string(),
            "the gradient of fc.bias (entry 1 = NaN) is not finite (NaN or infinity)"
        );
        let e = check_finite(|| "y".into(), &[f32::NEG_INFINITY]).unwrap_err();
        assert!(e.what.contains("entry 0 = -inf"), "{}", e.what);
    }

    #[test]
    fn progress_loss_sum_is_exact_through_json() {
        let mut p = EpochProgress::start(3, &[2, 0, 1]);
        p.add_loss(0.1, 7);
        p.add_loss(1.0 / 3.0, 5);
        let back: EpochProgress =
            serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
        assert_eq!(
            back.loss_sum().to_bits(),
            (0.0 + 0.1f64 * 7.0 + (1.0 / 3.0) * 5.0).to_bits()
        );
        assert_eq!(back.images, 12);
        assert_ne!(fingerprint(&[0, 1, 2]), fingerprint(&[0, 2, 1]));
    }
}
