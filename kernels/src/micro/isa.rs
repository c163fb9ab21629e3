//! The instruction-set paths, what this CPU has, and the one active path (`LIEPOSENET_ISA`).

use std::sync::OnceLock;

/// An instruction-set path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    Portable,
    Avx2,
    Avx512,
    Neon,
}

impl Isa {
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Neon => "neon",
        }
    }

    pub fn parse(s: &str) -> Option<Isa> {
        match s.trim().to_ascii_lowercase().as_str() {
            "portable" => Some(Isa::Portable),
            "avx2" => Some(Isa::Avx2),
            // The bf16 path's name: its f32 kernels are AVX-512's (see `crate::bf16`).
            "avx512" | "avx512bf16" => Some(Isa::Avx512),
            "neon" => Some(Isa::Neon),
            _ => None,
        }
    }

    /// Whether this CPU can run the path.
    pub fn supported(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "aarch64")]
            Isa::Neon => std::arch::is_aarch64_feature_detected!("neon"),
            _ => false,
        }
    }

    /// Whether loops outside the microkernels (pooling, packing, Winograd's transforms) may
    /// run their AVX2 + FMA builds on this path: it is AVX2 or AVX-512 and the CPU has AVX2 and
    /// FMA (every AVX-512 CPU does; checked anyway, since those builds are only sound there).
    #[inline]
    pub fn simd(self) -> bool {
        matches!(self, Isa::Avx2 | Isa::Avx512) && Isa::Avx2.supported()
    }
}

/// Every path this CPU can run, best last.
pub fn available() -> Vec<Isa> {
    [Isa::Portable, Isa::Avx2, Isa::Avx512, Isa::Neon]
        .into_iter()
        .filter(|i| i.supported())
        .collect()
}

/// The best path this CPU supports.
pub fn detected() -> Isa {
    *available().last().expect("portable is always available")
}

/// The path in use: `LIEPOSENET_ISA` if set (it must name a path this CPU supports), else
/// [`detected`]. Read once per process.
pub fn active() -> Isa {
    static ACTIVE: OnceLock<Isa> = OnceLock::new();
    *ACTIVE.get_or_init(|| match std::env::var("LIEPOSENET_ISA") {
        Ok(s) if !s.trim().is_empty() => {
            let isa = Isa::parse(&s).unwrap_or_else(|| {
                panic!("LIEPOSENET_ISA={s:?}: expected avx512bf16, avx512, avx2, portable or neon")
            });
            assert!(
                isa.supported(),
                "LIEPOSENET_ISA={s:?}: this CPU cannot run the {} path (it has {:?})",
                isa.name(),
                available()
            );
            isa
        }
        _ => detected(),
    })
}

/// Whether code outside the kernels may take its AVX2 + FMA builds: [`Isa::simd`] of the
/// [`active`] path (so `LIEPOSENET_ISA=portable` keeps every loop on the baseline build).
#[inline]
pub fn simd_ok() -> bool {
    active().simd()
}
