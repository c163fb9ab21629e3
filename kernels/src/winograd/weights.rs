//! The weight transform `U = G g Gᵀ`, written straight into the microkernel's packed A panels.

use super::plan::Plan;
use super::scratch::take_scratch;
#[cfg(target_arch = "x86_64")]
use super::simd;
use super::transform::{self, Shape, AMAX, LANES, V, Z};
use crate::micro::Micro;
use rayon::prelude::*;

/// (backward-data) the flipped, transposed kernel of a `[c_in, c_out, 3, 3]` tensor.
#[derive(Clone, Copy)]
pub(super) struct Weights<'a> {
    pub(super) w: &'a [f32],
    /// The second dimension of the stored tensor.
    pub(super) stored_c_in: usize,
    pub(super) flipped: bool,
    /// Per output channel factor (inference's folded batch-norm), applied to each tap before
    /// the transform: the same bits as transforming pre-scaled weights.
    pub(super) scale: Option<&'a [f32]>,
}

/// Transforms every kernel into packed A panels, panel-major: panel `p` (rows `p·mr ..`) holds,
/// for each ξ, `c_in` steps of `mr` floats, at `((p · T + ξ) · c_in + ci) · mr + lane`. Rows past
/// `c_out` stay zero.
pub(super) fn transform_weights<K: Shape>(
    micro: &Micro,
    c_out: usize,
    c_in: usize,
    wt: &Weights,
) -> Vec<f32> {
    // Padding rows (past c_out) may hold stale values from an earlier call: they only reach
    // GEMM output rows that the output transform never reads.
    let mut u = take_scratch(u_len::<K>(micro, c_out, c_in));
    transform_weights_into::<K>(micro, c_out, c_in, wt, &mut u);
    u
}

/// Floats of the transformed weights `U`.
pub(super) fn u_len<K: Shape>(micro: &Micro, c_out: usize, c_in: usize) -> usize {
    c_out.div_ceil(micro.mr) * K::T * c_in * micro.mr
}

/// Writes `U` into the front of `u` (at least [`u_len`] floats).
fn transform_weights_into<K: Shape>(
    micro: &Micro,
    c_out: usize,
    c_in: usize,
    wt: &Weights,
    u: &mut [f32],
) {
    let (mr, t) = (micro.mr, K::T);
    let panel = t * c_in * mr;
    let isa = micro.isa;
    u[..c_out.div_ceil(mr) * panel]
        .par_chunks_mut(panel)
        .enumerate()
        .for_each(|(p, up)| weight_panel::<K>(isa, wt, p, mr, c_out, c_in, up));
}

impl Plan<'_> {
    /// The transformed weights of [`Plan::forward_scaled`], to keep and reuse across calls
    /// with the same weights and scale (inference): pass them to [`Plan::forward_prepared`].
    pub fn prepare_forward_scaled(&self, w: &[f32], scale: &[f32]) -> Vec<f32> {
        let (micro, g) = (self.micro, self.g);
        assert_eq!(w.len(), g.w_len(), "winograd: w");
        assert_eq!(
            scale.len(),
            g.c_out,
            "winograd: one scale per output channel"
        );
        let wt = Weights {
            w,
            stored_c_in: g.c_in,
            flipped: false,
            scale: Some(scale),
        };
        let mut u = vec![0.0; by_tile!(self.tile, u_len(micro, g.c_out, g.c_in))];
        by_tile!(
            self.tile,
            transform_weights_into(micro, g.c_out, g.c_in, &wt, &mut u)
        );
        crate::bf16::pairs::to_pairs(micro, &mut u, g.c_in, crate::bf16::pairs::Operand::A);
        u
    }
}

isa_dispatch!(weight_panel => weight_panel_body(
    wt: &Weights, p: usize, mr: usize, c_out: usize, c_in: usize, up: &mut [f32],
));

/// Where the taps of one group of up to [`LANES`] output channels (`co0 ..`, one per lane)
/// sit in the stored weights: tap (co, ci, k) of the kernel as the convolution sees it at
/// `co·s_co + ci·s_ci + k·s_k + off0` (a flipped kernel reads its taps backwards).
#[derive(Clone, Copy)]
struct TapGroup {
    /// The group's first lane in its panel row (`co0 % mr`), the panel width and `c_in`.
    c0: usize,
    mr: usize,
    c_in: usize,
    co0: usize,
    lanes: usize,
    s_co: usize,
    s_ci: usize,
    s_k: isize,
    off0: usize,
    /// Per lane factor (1 where there is no scale, and past `lanes`).
    scale: V,
}

impl TapGroup {
    #[inline(always)]
    fn new(
        wt: &Weights,
        (c0, mr): (usize, usize),
        co0: usize,
        lanes: usize,
        c_in: usize,
    ) -> TapGroup {
        let (s_co, s_ci, s_k, off0) = if wt.flipped {
            (9, wt.stored_c_in * 9, -1isize, 8)
        } else {
            (wt.stored_c_in * 9, 9, 1, 0)
        };
        let last = (co0 + lanes - 1) * s_co + (c_in - 1) * s_ci + off0.max(8);
        assert!(last < wt.w.len(), "winograd: weights too short");
        let scale: V = std::array::from_fn(|l| match wt.scale {
            Some(sc) if l < lanes => sc[co0 + l],
            _ => 1.0,
        });
        TapGroup {
            c0,
            mr,
            c_in,
            co0,
            lanes,
            s_co,
            s_ci,
            s_k,
            off0,
            scale,
        }
    }
}

/// One packed A panel of `U`: output channels `p·mr ..`, lanes of up to [`LANES`] of them.
#[inline(always)]
fn weight_panel_body<K: Shape, const S: bool>(
    wt: &Weights,
    p: usize,
    mr: usize,
    c_out: usize,
    c_in: usize,
    up: &mut [f32],
) {
    for c0 in (0..mr).step_by(LANES) {
        let lanes = LANES.min(mr - c0).min(c_out.saturating_sub(p * mr + c0));
        if lanes == 0 {
            break;
        }
        let tg = TapGroup::new(wt, (c0, mr), p * mr + c0, lanes, c_in);
        #[cfg(target_arch = "x86_64")]
        if S {
            // SAFETY: S is true only inside the AVX2 + FMA dispatch.
            unsafe { weight_group_simd::<K>(wt, &tg, up) };
            continue;
        }
        weight_group_scalar::<K>(wt, &tg, up);
    }
}

/// The AVX2 part of [`weight_panel_body`]: lanes `c0 .. c0 + lanes` of the panel.
///
/// # Safety
/// The CPU must support AVX2 and FMA (callers run inside the AVX2 + FMA dispatch).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn weight_group_simd<K: Shape>(wt: &Weights, tg: &TapGroup, up: &mut [f32]) {
    let (c0, mr, c_in) = (tg.c0, tg.mr, tg.c_in);
    // SAFETY: AVX (contract).
    let sc = wt
        .scale
        .map(|_| unsafe { core::arch::x86_64::_mm256_loadu_ps(tg.scale.as_ptr()) });
    // A group that is a whole panel row (AVX-512's mr = 8, AVX2's 6) is staged for `STAGE`
    // channels at a time and copied out per ξ as one run; wider panels' groups go straight to
    // U, or through a buffer, `lanes` floats per ξ, where the group is narrower than 8.
    if c0 == 0 && mr <= LANES {
        // SAFETY: AVX2 + FMA (contract).
        return unsafe { weight_group_staged::<K>(wt, tg, sc, up) };
    }
    let direct = c0 + LANES <= mr;
    let mut buf = [0.0f32; AMAX * AMAX * LANES];
    for ci in 0..c_in {
        let off = ci * mr + c0;
        let (dst, stride) = match direct {
            true => (up[off..].as_mut_ptr(), c_in * mr),
            false => (buf.as_mut_ptr(), LANES),
        };
        assert!(!direct || off + (K::T - 1) * c_in * mr + LANES <= up.len());
        // SAFETY: AVX2 + FMA (contract); the T stores of 8 floats at `dst` + ξ·stride stay
        // inside this panel (asserted) or `buf`.
        unsafe { weight_channel::<K>(wt, tg, ci, sc, dst, stride) };
        if !direct {
            for xi in 0..K::T {
                let o = xi * c_in * mr + off;
                up[o..o + tg.lanes].copy_from_slice(&buf[xi * LANES..][..tg.lanes]);
            }
        }
    }
}

/// The transformed kernels of channel `ci` for the group's lanes, T stores of 8 floats at `dst`
/// + ξ · `stride`.
///
/// # Safety
/// AVX2 and FMA; those stores must be valid. Every tap of a lane below `lanes`, (co0 + l)·s_co
/// + ci·s_ci + 0..9, lies in the weights (checked in `TapGroup::new`).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn weight_channel<K: Shape>(
    wt: &Weights,
    tg: &TapGroup,
    ci: usize,
    sc: Option<core::arch::x86_64::__m256>,
    dst: *mut f32,
    stride: usize,
) {
    // SAFETY: as the contract.
    unsafe {
        simd::weight_group::<K>(
            wt.w.as_ptr().add(tg.co0 * tg.s_co + ci * tg.s_ci),
            tg.s_co,
            tg.lanes,
            wt.flipped,
            sc,
            dst,
            stride,
        )
    }
}

/// Channels per stage of [`weight_group_staged`]: 36 · 17 · 8 floats (20 KiB) stay in L1.
#[cfg(target_arch = "x86_64")]
const STAGE: usize = 16;

/// [`weight_group_simd`] where one group is a whole panel row (`mr` ≤ 8: AVX-512's 8, AVX2's
/// 6): `STAGE` channels are transformed into a buffer laid out as the panel (ξ, channel,
/// lane), then each ξ's run of `n · mr` floats is copied out whole. Written straight to U, each
/// channel's T stores land `c_in · mr` floats apart, T streams of part cache lines: on 256
/// channels (F4, 9.4 MB of U) that took a quarter of a forward at one thread, stalled on the
/// stores (a ninth, staged).
///
/// # Safety
/// As [`weight_group_simd`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn weight_group_staged<K: Shape>(
    wt: &Weights,
    tg: &TapGroup,
    sc: Option<core::arch::x86_64::__m256>,
    up: &mut [f32],
) {
    let (c_in, mr) = (tg.c_in, tg.mr);
    assert!(mr <= LANES);
    // Each channel's stores are 8 floats wide, `mr` apart: one channel's spill past its lanes
    // is overwritten by the next channel's, and the last slot's falls in the row's slack.
    let row = STAGE * mr + LANES - mr;
    let mut buf = [0.0f32; AMAX * AMAX * (STAGE + 1) * LANES];
    assert!(K::T * row <= buf.len());
    assert!(K::T * c_in * mr <= up.len());
    for c in (0..c_in).step_by(STAGE) {
        let n = STAGE.min(c_in - c);
        for ci in c..c + n {
            let dst = buf.as_mut_ptr().wrapping_add((ci - c) * mr);
            // SAFETY: AVX2 + FMA (contract); the T stores of 8 floats at ξ · row +
            // (ci − c) · mr end by ξ · row + (STAGE − 1) · mr + 8 ≤ (ξ + 1) · row, inside
            // `buf` (asserted).
            unsafe { weight_channel::<K>(wt, tg, ci, sc, dst, row) };
        }
        for xi in 0..K::T {
            let o = (xi * c_in + c) * mr;
            let (src, dst) = (&buf[xi * row..][..n * mr], &mut up[o..o + n * mr]);
            // By 8 floats in place of `copy_from_slice`'s call: runs of 96–128 floats.
            let mut d8 = dst.chunks_exact_mut(LANES);
            let mut s8 = src.chunks_exact(LANES);
            for (d, s) in (&mut d8).zip(&mut s8) {
                // SAFETY: AVX (contract); both chunks are LANES floats long.
                unsafe {
                    use core::arch::x86_64::*;
                    _mm256_storeu_ps(d.as_mut_ptr(), _mm256_loadu_ps(s.as_ptr()));
                }
            }
            d8.into_remainder().copy_from_slice(s8.remainder());
        }
    }
}

/// The scalar part of [`weight_panel_body`]: lanes `c0 .. c0 + lanes` of the panel.
#[inline(always)]
fn weight_group_scalar<K: Shape>(wt: &Weights, tg: &TapGroup, up: &mut [f32]) {
    let (c0, mr, c_in) = (tg.c0, tg.mr, tg.c_in);
    let aw = K::AW;
    for ci in 0..c_in {
        let mut g = [[Z; AMAX]; AMAX];
        for (ky, gy) in g.iter_mut().enumerate().take(3) {
            for (kx, gyx) in gy.iter_mut().enumerate().take(3) {
                let k = (ky * 3 + kx) as isize;
                let at = (ci * tg.s_ci + tg.off0) as isize + k * tg.s_k;
                let raw: V = std::array::from_fn(|l| {
                    if l < tg.lanes {
                        // SAFETY: at + (co0 + l)·s_co lies in the weights (`TapGroup::new`).
                        unsafe { *wt.w.get_unchecked(((tg.co0 + l) * tg.s_co) + at as usize) }
                    } else {
                        0.0
                    }
                });
                // Scaled before the transform: the bits of transforming scaled weights.
                *gyx = match wt.scale {
                    Some(_) => std::array::from_fn(|l| raw[l] * tg.scale[l]),
                    None => raw,
                };
            }
        }
        let u2 = transform::weight_2d::<K>(g);
        for (i, ui) in u2.iter().enumerate().take(K::AH) {
            for (j, uij) in ui.iter().enumerate().take(aw) {
                let off = ((i * aw + j) * c_in + ci) * mr + c0;
                let dst = &mut up[off..off + tg.lanes];
                if tg.lanes == LANES {
                    // SAFETY: `dst` is LANES floats long.
                    unsafe { (dst.as_mut_ptr() as *mut V).write_unaligned(*uij) };
                } else {
                    for l in 0..LANES {
                        if l < tg.lanes {
                            dst[l] = uij[l];
                        }
                    }
                }
            }
        }
    }
}
