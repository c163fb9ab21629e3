//! The crate's one run-time ISA switch for its own element-wise loops: [`simd_fn!`] compiles a
//! body twice and picks the AVX2 + FMA copy exactly when the kernels crate runs its AVX2 path
//! ([`lieposenet_kernels::micro::simd_ok`]), so src/ and kernels/ always agree on the ISA.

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
