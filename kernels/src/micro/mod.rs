//! Register-blocked GEMM microkernels, one per instruction set, chosen once at run time.
//!
//! A microkernel computes one `mr × nr` tile of `C (+)= A · B` from two packed panels:
//! - an A panel holds `kc` steps of `mr` contiguous floats (`a[k * mr + i]` = A(i, k)),
//! - a B panel holds `kc` steps of `nr` contiguous floats (`b[k * nr + j]` = B(k, j)).
//!
//! Packed matrices are sequences of such panels: a packed A of `m × k` is `ceil(m / mr)` panels
//! of `k * mr` floats (rows past `m` zero), a packed B of `k × n` is `ceil(n / nr)` panels of
//! `k * nr` floats (columns past `n` zero). A K-block `k0..k0+kc` of panel `p` starts at
//! `p * k * mr + k0 * mr` (A) or `p * k * nr + k0 * nr` (B), so callers may block K freely.
//! Convolution drivers write B panels straight from images or Winograd transforms; [`Micro::pack_a`]
//! and [`Micro::pack_b`] pack ordinary strided matrices.
//!
//! `LIEPOSENET_ISA=avx512|avx2|portable` (read once) forces a path at or below what the CPU has,
//! so the tests can cover every path the machine runs; [`Micro::for_isa`] gives any path directly.
//!
//! This is the crate's one run-time ISA decision: every kernel asks [`active`] (or the `isa` of
//! the [`Micro`] it was handed) and never the CPU directly. Loops outside the microkernels that
//! have AVX2 + FMA builds (pooling, packing, Winograd's transforms) take them exactly when
//! [`Isa::simd`] of that path holds ([`simd_ok`] for the active path), so forcing
//! `LIEPOSENET_ISA=portable` or `avx2` forces every kernel.

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "aarch64")]
mod neon;
mod portable;

mod isa;
mod kernel;

pub use isa::{active, available, detected, simd_ok, Isa};
pub(crate) use kernel::{pack_panels_raw, TileFn};
pub use kernel::{Micro, MAX_TILE};

// The map from a path to its kernels lives here, beside the per-ISA files it names, so those
// files (which build `Micro`s) and `kernel.rs` never import one another.
impl Micro {
    /// The kernel of a path; panics if this CPU cannot run it.
    pub fn for_isa(isa: Isa) -> &'static Micro {
        assert!(
            isa.supported(),
            "the {} path is not supported on this CPU",
            isa.name()
        );
        match isa {
            Isa::Portable => &portable::MICRO,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => &avx2::MICRO,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => &avx512::MICRO,
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => &neon::MICRO,
            #[allow(unreachable_patterns)]
            _ => unreachable!("unsupported ISA passed the support check"),
        }
    }

    /// A bf16 pair kernel (see [`Micro::pairs`]) of 8 × `nr` tiles on `isa`'s packers, for the
    /// kernels `crate::bf16` defines. Edge tiles go through a buffer.
    pub(crate) const fn bf16_pairs(isa: Isa, nr: usize, tile: TileFn) -> Micro {
        #[cfg(target_arch = "x86_64")]
        let pack_t: kernel::PackTFn = match isa {
            Isa::Avx2 | Isa::Avx512 => avx2::pack_t,
            _ => kernel::pack_t_scalar,
        };
        #[cfg(not(target_arch = "x86_64"))]
        let pack_t: kernel::PackTFn = kernel::pack_t_scalar;
        Micro {
            isa,
            mr: 8,
            nr,
            tile,
            partial: None,
            pack_t,
            pairs: true,
        }
    }

    /// The kernel of the [`active`] path.
    pub fn active() -> &'static Micro {
        Micro::for_isa(active())
    }

    /// Every kernel this CPU runs: each path's default and its narrower variants.
    pub fn all() -> Vec<&'static Micro> {
        let mut v: Vec<&'static Micro> = Vec::new();
        for isa in available() {
            let m = Micro::for_isa(isa);
            for k in [m, m.for_columns(64)] {
                if !v.iter().any(|o| std::ptr::eq(*o, k)) {
                    v.push(k);
                }
            }
        }
        v
    }

    /// This kernel, or a narrower one of the same path when `n` columns would leave more than
    /// an eighth of this one's work as padding (AVX-512: 8×32 instead of 8×48 for n = 64,
    /// measured +10 % on layer 1's Winograd backward-weight; at n = 128 or 256 it was even).
    pub fn for_columns(&self, n: usize) -> &Micro {
        #[cfg(target_arch = "x86_64")]
        if self.isa == Isa::Avx512
            && !self.pairs
            && (n.div_ceil(self.nr) * self.nr - n) * 8 > n
            && n.div_ceil(32) * 32 < n.div_ceil(self.nr) * self.nr
        {
            return &avx512::MICRO_8X32;
        }
        let _ = n;
        self
    }
}
