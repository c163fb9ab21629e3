//! `--precision`: the arithmetic of the convolutions, set once per process.
//!
//! bf16 is PyTorch CPU autocast's recipe: the direct convolutions take bf16 inputs and
//! weights and sum in f32, while master weights, batch-norm, the loss, Adam and checkpoints
//! stay f32; the 3×3 stride-1 layers keep f32 Winograd (more accurate) wherever a cost model
//! finds it faster than bf16 direct. docs/benchmarks.md has the per-layer choice and the speed
//! beside PyTorch.

use super::error::{Result, RunError};
use crate::model::cli_enum::cli_enum;
use lieposenet_kernels as k;

cli_enum! {
    /// The arithmetic of the convolutions (`--precision`).
    #[derive(Default)]
    pub enum Precision {
        #[default]
        Fp32 = "fp32",
        Bf16 = "bf16",
    }
    parse_error = |s| format!("unknown precision {s:?}; expected fp32 or bf16");
}

/// Makes `p` the process's precision. bf16 on a CPU without AVX512-BF16 is refused, naming
/// the missing feature, unless `LIEPOSENET_ISA=portable` asks for the portable emulation.
pub fn apply(p: Precision) -> Result<()> {
    match p {
        Precision::Fp32 => k::set_precision(k::Precision::Fp32),
        Precision::Bf16 => {
            k::bf16::available().map_err(RunError::Precision)?;
            k::set_precision(k::Precision::Bf16);
        }
    }
    Ok(())
}

/// The kernel path a precision runs on this machine, for reports: `fp32 (avx512)`,
/// `bf16 (avx512bf16)`.
pub fn describe(p: Precision) -> String {
    match p {
        Precision::Fp32 => format!("fp32 ({})", k::micro::active().name()),
        Precision::Bf16 => format!("bf16 ({})", k::bf16::bf16_path().name()),
    }
}
