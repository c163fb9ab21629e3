//! Winograd convolution for 3×3, stride-1 layers: forward, backward-data and backward-weight.
//!
//! Tiles: F(2×2,3×3) (points 0, ±1, ∞; 16 transformed values per tile, 2.25× fewer multiplies
//! than direct), F(4×4,3×3) (points 0, ±1, ±2, ∞; 36 values, 4× fewer) and the rectangular
//! F(2×3,3×3) and F(4×3,3×3) (F(3,3) along columns, points 0, ±1, 2, ∞; 20 and 30 values),
//! which cover planes 3 or 6 wide (ResNet34's layers 3-4 at 64×85, layer 4 at 128×171) without
//! computing outputs past the plane. See `transform` for the matrices. Output tiles cover the output plane from its top-left corner; tiles that
//! stick out of the bottom or right edge read zeros past the image and drop their outputs past
//! the plane (that waste is part of the cost model in [`choose`]).
//!
//! Forward (and backward-data, which is the forward convolution of `dy` padded by `2 - p` with
//! the flipped, transposed kernel): the transformed weights `U[ξ]` (c_out × c_in per ξ) are
//! written once per call straight into the microkernel's packed A panels. Tiles are cut into
//! blocks of whole B panels (`nr` tiles); one task owns a (tile block, c_out block) pair and runs
//! the fused chain input transform → one GEMM per ξ → output transform on buffers sized to stay
//! near the core's L2, writing its own output pixels only.
//!
//! Backward-weight is the exact gradient of that forward: `dM = A dY Aᵀ` per tile (the adjoint of
//! the output transform), `dU[ξ] = Σ_tiles dM[ξ] V[ξ]ᵀ` (GEMMs whose K dimension is the tiles)
//! and `dW = Gᵀ dU G`. Tiles are processed in fixed chunks: the chunk's `dM` and `V` are written
//! as packed A and B panels, then one task per ξ accumulates into `dU[ξ]`.
//!
//! Data transforms: the 2-D transforms run along rows, then combine whole rows (no transpose
//! in between, see `transform`); moving tile rows into lane vectors and output rows back out
//! uses the AVX register transposes of `simd` on the AVX2 and AVX-512 paths (bit-identical to
//! the scalar moves, which the portable path keeps; a unit test compares them). There the
//! forward (and backward-data) input and 4-wide output transforms run on ymm registers from
//! masked loads to masked stores, with no tile array zero-filled per group: on a Skylake-SP
//! Xeon that made layers 1–3's forward 1.2–1.7× faster (`benches/winograd.rs`).
//!
//! Determinism: every partition (blocks, chunks, tasks) is a function of the geometry and the
//! microkernel's tile shape only, every output element is written by one task, and every sum
//! runs in a fixed order (backward-weight: chunk after chunk, K order inside the microkernel),
//! so results are bit-identical for any thread count.
//!
//! Scratch memory (f32 words; `T` = 16 or 36, `r(c)` = c rounded up to the tile shape):
//! forward / backward-data hold `U` (`T · r(c_out) · c_in`) plus, per worker thread, one block
//! pair (`V` and the GEMM output) of at most max([`BLOCK_BUDGET`], `T · (c_in + r(c_out)) · nr`);
//! backward-weight holds `dU` (`T · r(c_out) · r(c_in)`) plus the chunk panels
//! (`T · (r(c_in) + r(c_out)) · kt`, about [`BW_CHUNK_BUDGET`]), except when all tiles fit one
//! chunk: then each c_out panel's task holds only its own `T · mr · r(c_in)` rows of dU. One `U`/`dU` buffer (the
//! largest so far) is cached between calls. With the 8×48 AVX-512 kernel and `choose`'s tiles
//! on ResNet34: `U` is 0.6 / 2.4 / 9.4 / 16.8 MB for layers 1–4 (F4, F4, F4, F2; F4 on 512
//! channels would need 37.7 MB), block pairs at most 3.5 MB per thread, and backward-weight
//! peaks at 25.7 MB (layer 4: 17.3 MB `dU` + 8.4 MB chunk). On layer 1, backward-weight
//! instead keeps one `dU` per fixed tile range (8 × 0.6 MB with the 8×32 kernel it takes
//! there) and, per worker thread, panels for 32 tiles (`T · (r(c_in) + r(c_out)) · 32`).
//!
//! Layout: `tiles` (tile sizes, the output tiling, input windows and the padded input copy),
//! `weights` (the weight transform into packed A panels), `forward` (forward and
//! backward-data), `backward_weight`, `cost_model` ([`choose`]), `scratch` (the cached `U` /
//! `dU` buffer), `transform` (the matrices), `simd` (AVX register moves), `simd512` (the
//! forward and backward-data transforms on 16 tiles at once, for the AVX-512 path) and `wide`
//! (whether those run, asked by the transforms and the cost model alike).
//!
//! SIMD dispatch: the data-movement bodies are generic over `const S: bool` and defined through
//! `isa_dispatch!`, which runs their AVX2 + FMA build exactly when the microkernel's path
//! [`Isa::simd`] allows it (the crate's one ISA decision, so `LIEPOSENET_ISA=portable` keeps
//! every loop here scalar). On the AVX-512 path the forward and backward-data transforms run
//! their 16-tile build instead (`wide`): 1.1–2.0× faster on ResNet34's F4 layers, as
//! fast on the 512-channel F2 ones (`benches/winograd_lanes.rs`, docs/benchmarks.md).

/// Runs `$f::<S>($args)` for the [`transform::Shape`] of `$tile`.
macro_rules! by_tile {
    ($tile:expr, $f:ident ($($arg:expr),* $(,)?)) => {
        match $tile {
            $crate::winograd::Tile::F2 => $f::<$crate::winograd::tiles::S2>($($arg),*),
            $crate::winograd::Tile::F4 => $f::<$crate::winograd::tiles::S4>($($arg),*),
            $crate::winograd::Tile::F2x3 => $f::<$crate::winograd::tiles::S2x3>($($arg),*),
            $crate::winograd::Tile::F4x3 => $f::<$crate::winograd::tiles::S4x3>($($arg),*),
        }
    };
}

/// Unit tests switch the SIMD data movement off to compare it with the scalar code bit for
/// bit on the same microkernel.
#[cfg(test)]
static FORCE_SCALAR: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Whether the AVX2 + FMA build of the data movement runs for microkernel path `isa`.
#[inline(always)]
fn simd_for(isa: Isa) -> bool {
    #[cfg(test)]
    if FORCE_SCALAR.load(std::sync::atomic::Ordering::Relaxed) {
        return false;
    }
    isa.simd()
}

/// Defines `$name::<K>(isa, args..)`, which runs the `#[inline(always)]` body `$body::<K>`
/// compiled for AVX2 + FMA on the AVX2 and AVX-512 paths, so the 8-lane loops of the transforms
/// become ymm code. (Compiled for AVX-512 instead, LLVM turns the F4 transposes into gathers and
/// scatters, which measured 1.5–2× slower.) The transforms use no FMA contraction, so every
/// variant gives the same bits.
/// The form with `or $wide` first offers the call to `$wide::<K>(args..)` (an `unsafe fn`
/// needing AVX-512F, VL and DQ, which returns false where its shape does not suit it) wherever
/// [`wide::wide_input`] holds.
macro_rules! isa_dispatch {
    ($name:ident => $body:ident ($($arg:ident : $ty:ty),* $(,)?)) => {
        isa_dispatch!(@ $name => $body ($($arg : $ty),*), |_isa| false);
    };
    ($name:ident => $body:ident ($($arg:ident : $ty:ty),* $(,)?) or $wide:ident) => {
        isa_dispatch!(@ $name => $body ($($arg : $ty),*), |isa| {
            // SAFETY: `wide_input` checked AVX-512F, VL and DQ.
            $crate::winograd::wide::wide_input(isa) && unsafe { $wide::<K>($($arg),*) }
        });
    };
    (@ $name:ident => $body:ident ($($arg:ident : $ty:ty),*), $try_wide:expr) => {
        #[allow(clippy::too_many_arguments)]
        fn $name<K: Shape>(isa: $crate::micro::Isa, $($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v256<K: Shape>($($arg: $ty),*) {
                    $body::<K, true>($($arg),*)
                }
                if $crate::winograd::simd_for(isa) {
                    #[allow(clippy::redundant_closure_call)]
                    if ($try_wide)(isa) {
                        return;
                    }
                    // SAFETY: the CPU supports AVX2 and FMA (`Isa::simd` checks it).
                    return unsafe { v256::<K>($($arg),*) };
                }
            }
            let _ = isa;
            $body::<K, false>($($arg),*)
        }
    };
}

mod backward_weight;
mod cost_model;
mod forward;
mod plan;
mod scratch;
#[cfg(target_arch = "x86_64")]
mod simd;
#[cfg(target_arch = "x86_64")]
mod simd512;
#[cfg(test)]
mod tests;
mod tiles;
mod transform;
mod weights;
mod wide;

pub use backward_weight::{backward_weight, BW_CHUNK_BUDGET};
pub use cost_model::{bf16_direct_ns, choose, modelled_ns, modelled_terms, Pass};
pub use forward::{backward_data, forward, BLOCK_BUDGET};
pub use plan::{supports, Plan};
pub use scratch::release_scratch;
pub use tiles::Tile;
pub use wide::force_narrow_transforms;

use crate::micro::Isa;
