//! bf16 GEMM with fp32 accumulation: the foundation of issue 30's bf16 precision.
//!
//! Two paths compute the same bits: [`Bf16Path::Avx512Bf16`] runs `vdpbf16ps`, and
//! [`Bf16Path::Portable`] emulates that instruction step by step in scalar f32, so the
//! numerics of the hardware path can be tested on any machine.
//!
//! The instruction, per fp32 lane `i` (Intel SDM, `VDPBF16PS`): two fused multiply-adds,
//! each rounded to nearest even on its own, the odd (high) bf16 of the pair first:
//! `acc = fma(a[2i+1], b[2i+1], acc); acc = fma(a[2i], b[2i], acc)`, with denormal inputs
//! (the bf16 operands and the accumulator) read as zero and tiny results flushed to zero,
//! whatever MXCSR says (details, NaNs included, at [`dp_step`]). `kernels/tests/bf16.rs`
//! checks this against the real instruction on random and special operands.
//!
//! Packing puts element `2p` of K in the high half of each 32-bit pair and `2p + 1` in the
//! low half, so the instruction's order is plain K order: `C[i][j]` is the f32 sum
//! `((c + a0 b0) + a1 b1) + ...`, each step one [`dp_step`]. An odd K is padded with a
//! `+0 × −0` product, which leaves every accumulator (±0 included) unchanged.

#[cfg(target_arch = "x86_64")]
mod avx512bf16;
mod emu;
mod pack;
pub(crate) mod pairs;
mod portable;

pub use emu::{bf16_slice_to_f32, bf16_to_f32, dp_pair, dp_step, f32_slice_to_bf16, f32_to_bf16};

use crate::micro::{Isa, Micro};
use pack::{pack_a, pack_b, TileFn, MR, NR};
use std::sync::OnceLock;

/// The pair microkernels the convolution drivers run in bf16 (see [`Micro::pairs`]).
// Both paths share the tile width: the drivers' super-blocks (whose partial sums col2im adds)
// are cut to whole panels, so the width is part of the arithmetic.
static MICRO_PORTABLE: Micro = Micro::bf16_pairs(Isa::Portable, PAIR_NR, portable::micro_tile);
#[cfg(target_arch = "x86_64")]
static MICRO_AVX512BF16: Micro = Micro::bf16_pairs(Isa::Avx512, PAIR_NR, avx512bf16::micro_tile);
/// The pair kernels' tile width.
const PAIR_NR: usize = 48;

/// The convolution drivers' pair kernel of a path (panics if this CPU cannot run it).
pub fn micro_on(path: Bf16Path) -> &'static Micro {
    assert!(
        path.supported(),
        "bf16 path {} not supported on this CPU",
        path.name()
    );
    match path {
        Bf16Path::Portable => &MICRO_PORTABLE,
        #[cfg(target_arch = "x86_64")]
        Bf16Path::Avx512Bf16 => &MICRO_AVX512BF16,
        #[cfg(not(target_arch = "x86_64"))]
        Bf16Path::Avx512Bf16 => unreachable!("checked by supported()"),
    }
}

/// Rows of A per call of an [`OffsetsFn`].
pub(crate) const OFFSETS_MR: usize = pack::MR;

/// The implicit-GEMM pair kernel: `C[OFFSETS_MR × 16·nv] =` (from +0, or from C's own values
/// with `accumulate`) the sum over `kp` pairs `p` of A's step `p` (`OFFSETS_MR` words, each
/// broadcast) against the `16·nv` words of B at `b + offs[p]`, in order of `p`: B is read in
/// place (an input's pair planes), not from a packed panel. `nv` is 1 to 3.
///
/// # Safety
/// `a` holds `kp * OFFSETS_MR` words, `offs` `kp` offsets, each with `16 * nv` readable words
/// at `b + offs[p]`; `c` is valid for `OFFSETS_MR` rows of `16 * nv` floats at stride `rsc`.
pub(crate) type OffsetsFn = unsafe fn(
    nv: usize,
    kp: usize,
    a: *const u32,
    b: *const u32,
    offs: *const u32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
);

/// Output pixels per call of a [`PixelsFn`].
pub(crate) const PIX_MR: usize = pack::PIX_MR;

/// The implicit-GEMM pair kernel with output channels across the lanes, for small planes:
/// `C[PIX_MR × 64] =` (from +0, or from C's own values with `accumulate`) the sum over `kp` pairs `p` of the weights' step `p` (64
/// words, one per output channel) against output pixel `r`'s input word at `rows[r] +
/// offs[p]`, in order of `p`, the weight word first (as every pair kernel).
///
/// # Safety
/// `rows` holds `PIX_MR` pointers, each with a readable word at `rows[r] + offs[p]` for every
/// `p < kp`; `offs` holds `kp` offsets and `b` `kp * 64` words; `c` is valid for `PIX_MR`
/// rows of 64 floats at stride `rsc`.
pub(crate) type PixelsFn = unsafe fn(
    kp: usize,
    rows: *const *const u32,
    offs: *const u32,
    b: *const u32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
);

/// The [`PixelsFn`] of pair kernel `mk` (its ISA says which path).
pub(crate) fn pixels_kernel(mk: &Micro) -> PixelsFn {
    assert!(mk.pairs, "pixels kernel: not a pair kernel");
    match mk.isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => avx512bf16::micro_pixels,
        _ => portable::micro_pixels,
    }
}

/// The [`OffsetsFn`] of pair kernel `mk` (its ISA says which path).
pub(crate) fn offsets_kernel(mk: &Micro) -> OffsetsFn {
    assert!(mk.pairs, "offsets kernel: not a pair kernel");
    match mk.isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => avx512bf16::micro_offsets,
        _ => portable::micro_offsets,
    }
}

/// The pair kernel of [`bf16_path`].
pub fn micro() -> &'static Micro {
    micro_on(bf16_path())
}

/// The bf16 GEMM implementations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Bf16Path {
    /// Scalar emulation of `vdpbf16ps`; runs everywhere.
    Portable,
    /// `vdpbf16ps` (AVX512-BF16 with AVX-512F).
    Avx512Bf16,
}

impl Bf16Path {
    pub fn name(self) -> &'static str {
        match self {
            Bf16Path::Portable => "portable",
            Bf16Path::Avx512Bf16 => "avx512bf16",
        }
    }

    /// Whether this CPU can run the path.
    pub fn supported(self) -> bool {
        match self {
            Bf16Path::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Bf16Path::Avx512Bf16 => {
                is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bf16")
            }
            #[cfg(not(target_arch = "x86_64"))]
            Bf16Path::Avx512Bf16 => false,
        }
    }
}

/// `LIEPOSENET_ISA` (the crate-wide switch, see [`crate::micro`]), lower case; `None` unset.
fn forced_isa() -> Option<String> {
    let s = std::env::var("LIEPOSENET_ISA").ok()?;
    let s = s.trim().to_ascii_lowercase();
    (!s.is_empty()).then_some(s)
}

/// The path [`gemm_bf16`] and [`micro`] use: AVX512-BF16 where the CPU has it and
/// `LIEPOSENET_ISA` is unset or `avx512bf16`; portable otherwise (`LIEPOSENET_ISA=avx512`,
/// `avx2` or `portable` force a path without bf16 instructions). Read once per process.
pub fn bf16_path() -> Bf16Path {
    static PATH: OnceLock<Bf16Path> = OnceLock::new();
    *PATH.get_or_init(|| {
        let hw = matches!(forced_isa().as_deref(), None | Some("avx512bf16"));
        if hw && Bf16Path::Avx512Bf16.supported() {
            Bf16Path::Avx512Bf16
        } else {
            Bf16Path::Portable
        }
    })
}

/// The bf16 path `--precision bf16` may run on this CPU: the portable emulation only when
/// `LIEPOSENET_ISA=portable` asks for it (it is far slower than f32), else AVX512-BF16, or an
/// error naming the missing CPU feature.
pub fn available() -> Result<Bf16Path, String> {
    const PORTABLE: &str = "set LIEPOSENET_ISA=portable to run the portable bf16 emulation \
                            instead (the same bits, but many times slower than fp32)";
    match (bf16_path(), forced_isa()) {
        (Bf16Path::Avx512Bf16, _) => Ok(Bf16Path::Avx512Bf16),
        (Bf16Path::Portable, Some(s)) if s == "portable" => Ok(Bf16Path::Portable),
        (Bf16Path::Portable, Some(s)) if s != "avx512bf16" => Err(format!(
            "LIEPOSENET_ISA={s} forces a path without bf16 instructions (the bf16 paths are \
             avx512bf16 and portable); {PORTABLE}"
        )),
        (Bf16Path::Portable, _) => Err(format!(
            "this CPU lacks AVX512-BF16 (`avx512_bf16` with `avx512f` in /proc/cpuinfo), which \
             bf16 needs; {PORTABLE}"
        )),
    }
}

/// `C (+)= A·B` on bf16 inputs with f32 accumulation, on [`bf16_path`]. `a` is row-major
/// `m × k`, `b` row-major `k × n`, `c` row-major `m × n`; without `accumulate` C is
/// overwritten. Every path gives the same bits (see the module docs for the order).
pub fn gemm_bf16(
    m: usize,
    n: usize,
    k: usize,
    a: &[u16],
    b: &[u16],
    c: &mut [f32],
    accumulate: bool,
) {
    gemm_bf16_on(bf16_path(), m, n, k, a, b, c, accumulate);
}

/// [`gemm_bf16`] on a given path (panics if this CPU cannot run it): for tests and benches.
#[allow(clippy::too_many_arguments)]
pub fn gemm_bf16_on(
    path: Bf16Path,
    m: usize,
    n: usize,
    k: usize,
    a: &[u16],
    b: &[u16],
    c: &mut [f32],
    accumulate: bool,
) {
    assert!(
        path.supported(),
        "bf16 path {} not supported on this CPU",
        path.name()
    );
    assert_eq!(a.len(), m * k, "gemm_bf16: a is not m × k");
    assert_eq!(b.len(), k * n, "gemm_bf16: b is not k × n");
    assert_eq!(c.len(), m * n, "gemm_bf16: c is not m × n");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c.fill(0.0);
        }
        return;
    }
    let kp = k.div_ceil(2);
    let pa = pack_a(m, k, a);
    let pb = pack_b(k, n, b);
    let kernel: TileFn = match path {
        Bf16Path::Portable => portable::tile,
        #[cfg(target_arch = "x86_64")]
        Bf16Path::Avx512Bf16 => avx512bf16::tile,
        #[cfg(not(target_arch = "x86_64"))]
        Bf16Path::Avx512Bf16 => unreachable!("checked by supported()"),
    };
    let mut tile = [0f32; MR * NR];
    for (jp, bp) in pb.chunks_exact(kp * NR).enumerate() {
        let (j0, cols) = (jp * NR, NR.min(n - jp * NR));
        for (ip, ap) in pa.chunks_exact(kp * MR).enumerate() {
            let (i0, rows) = (ip * MR, MR.min(m - ip * MR));
            tile.fill(0.0);
            if accumulate {
                for r in 0..rows {
                    let src = &c[(i0 + r) * n + j0..][..cols];
                    tile[r * NR..][..cols].copy_from_slice(src);
                }
            }
            kernel(kp, ap, bp, &mut tile);
            for r in 0..rows {
                c[(i0 + r) * n + j0..][..cols].copy_from_slice(&tile[r * NR..][..cols]);
            }
        }
    }
}
