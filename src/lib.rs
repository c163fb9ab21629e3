//! lieposenet: a pure-Rust engine for training camera-pose regression networks on CPUs.
//!
//! Data flows one way: [`data`] → [`model`] recorded on an [`autodiff::Tape`] → [`loss`]
//! (closed-form value and gradient, built on [`lie`]) → `Tape::backward` → [`optim`] →
//! [`io`] checkpoints and [`train`] metrics.

/// `fn $name(args) -> R` running `$body` (an `#[inline(always)]` fn of the calling module) from
/// a copy compiled for AVX2 + FMA when [`lieposenet_kernels::micro::simd_ok`], else from the
/// baseline build: element-wise passes get 8-lane code while the crate targets the baseline CPU.
/// Rust never contracts a multiply and an add into an FMA, so both copies give the same bits.
macro_rules! simd_fn {
    ($(#[$m:meta])* fn $name:ident($($a:ident: $t:ty),* $(,)?) -> $r:ty => $body:ident) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        fn $name($($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2($($a: $t),*) -> $r {
                    $body($($a),*)
                }
                if lieposenet_kernels::micro::simd_ok() {
                    // SAFETY: the active kernels path runs on AVX2 + FMA, so this CPU has both.
                    return unsafe { avx2($($a),*) };
                }
            }
            $body($($a),*)
        }
    };
}
pub(crate) use simd_fn;

// Engine: tensors, the tape, differentiable ops, layers, Adam.
pub mod autodiff;
pub mod memory;
pub mod nn;
pub mod ops;
pub mod optim;
pub mod params;
pub mod pool;
pub mod profile;
pub mod tensor;

// Domain: SE(3), the pose losses, ResNet/PoseNet, datasets, weights and checkpoints, metrics.
pub mod baseline;
pub mod data;
pub mod io;
pub mod lie;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod pose;

// Uncertainty: library code on arrays of frames.
pub mod uncertainty;

// Running: trainer, checkpoints, restore, predict, MPI, bench.
pub mod run;

// Reports: Table I, figures, seed groups, `eval --uncertainty`.
pub mod report;

#[doc(hidden)]
pub mod fuzzing;

pub use autodiff::{Tape, Var};
pub use params::{Gradients, ParamId, ParamStore};
pub use pose::Pose;
pub use tensor::Tensor;
