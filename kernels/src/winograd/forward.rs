//! Forward and backward-data: the fused input transform → one GEMM per ξ → output transform
//! over blocks of tiles (see the module comment of [`super`]).

use super::plan::Plan;
use super::scratch::give_scratch;
#[cfg(target_arch = "x86_64")]
use super::simd;
#[cfg(target_arch = "x86_64")]
use super::simd512;
use super::tiles::Tile;
use super::tiles::{load_tiles, Tiles, Window, PATCH};
use super::transform::{self, Shape, AMAX, LANES, V, Z};
use super::weights::{transform_weights, u_len, Weights};
use crate::geom::Conv2dGeom;
use crate::micro::Micro;
use crate::par::SendPtr;
use rayon::prelude::*;

/// Float budget of one forward task's transformed-input block plus GEMM-output block (1 MiB,
/// below a core's L2), which bounds how many tiles a block holds.
pub const BLOCK_BUDGET: usize = 1 << 18;
/// Forward / backward-data aim for at least this many tasks (fixed, not the thread count).
/// Splitting c_out repeats the input transform per c_out block, so this stays small.
const TARGET_TASKS: usize = 4;

/// `y = conv(x, w)` by Winograd; `y` is overwritten. Panics unless
/// [`supports`](super::plan::supports)`(g)`.
pub fn forward(g: &Conv2dGeom, tile: Tile, x: &[f32], w: &[f32], y: &mut [f32]) {
    Plan::new(Micro::active(), g, tile).forward(x, w, y)
}

/// `dx = conv_backward_data(dy, w)` by Winograd; `dx` is overwritten.
pub fn backward_data(g: &Conv2dGeom, tile: Tile, dy: &[f32], w: &[f32], dx: &mut [f32]) {
    Plan::new(Micro::active(), g, tile).backward_data(dy, w, dx)
}

impl Plan<'_> {
    /// [`forward`] on this plan's microkernel (the tests run every path the CPU has).
    pub fn forward(&self, x: &[f32], w: &[f32], y: &mut [f32]) {
        self.forward_weights(x, w, None, y)
    }

    /// [`forward`] with the kernel of output channel `co` scaled by `scale[co]`: the same
    /// bits as [`forward`] on the weights `w[co, ..] * scale[co]`, without writing them out.
    pub fn forward_scaled(&self, x: &[f32], w: &[f32], scale: &[f32], y: &mut [f32]) {
        self.forward_weights(x, w, Some(scale), y)
    }

    /// The forward, with the weights scaled per output channel where `scale` is given.
    fn forward_weights(&self, x: &[f32], w: &[f32], scale: Option<&[f32]>, y: &mut [f32]) {
        let g = self.g;
        g.check_lens(x.len(), w.len(), y.len(), ["x", "w", "y"]);
        if let Some(scale) = scale {
            assert_eq!(
                scale.len(),
                g.c_out,
                "winograd: one scale per output channel"
            );
        }
        if y.is_empty() {
            return;
        }
        let wt = Weights {
            w,
            stored_c_in: g.c_in,
            flipped: false,
            scale,
        };
        by_tile!(self.tile, conv_core(self.micro, g, &wt, x, y))
    }

    /// [`backward_data`] on this plan's microkernel.
    pub fn backward_data(&self, dy: &[f32], w: &[f32], dx: &mut [f32]) {
        let g = self.g;
        g.check_lens(dx.len(), w.len(), dy.len(), ["dx", "w", "dy"]);
        if dx.is_empty() {
            return;
        }
        // dx[ci, iy, ix] = Σ dy[co, iy + ph - ky, ix + pw - kx] w[co, ci, ky, kx]: a stride-1
        // correlation of dy (padded by 2 - p) with w'[ci, co, a, b] = w[co, ci, 2 - a, 2 - b].
        let gt = Conv2dGeom {
            n: g.n,
            c_in: g.c_out,
            h: g.out_h(),
            w: g.out_w(),
            c_out: g.c_in,
            kh: 3,
            kw: 3,
            sh: 1,
            sw: 1,
            ph: 2 - g.ph,
            pw: 2 - g.pw,
        };
        debug_assert_eq!((gt.out_h(), gt.out_w()), (g.h, g.w));
        let wt = Weights {
            w,
            stored_c_in: g.c_in,
            flipped: true,
            scale: None,
        };
        by_tile!(self.tile, conv_core(self.micro, &gt, &wt, dy, dx))
    }

    /// [`Plan::forward_scaled`] from weights transformed once by
    /// [`Plan::prepare_forward_scaled`] (same microkernel, tile and weight shape): the same
    /// bits.
    pub fn forward_prepared(&self, u: &[f32], x: &[f32], y: &mut [f32]) {
        let (micro, g) = (self.micro, self.g);
        let need = by_tile!(self.tile, u_len(micro, g.c_out, g.c_in));
        assert_eq!(u.len(), need, "winograd: prepared weights of another shape");
        assert_eq!(x.len(), g.x_len(), "winograd: x");
        assert_eq!(y.len(), g.y_len(), "winograd: y");
        if y.is_empty() {
            return;
        }
        by_tile!(self.tile, conv_core_u(micro, g, u, x, y))
    }
}

/// The forward blocking: `nb` tiles per block (a multiple of `nr`), `cobp` c_out panels per task.
#[derive(Clone, Copy, Debug)]
pub(super) struct FwdPlan {
    nb: usize,
    nblocks: usize,
    cobp: usize,
    pub(super) ncob: usize,
}

impl FwdPlan {
    fn new(micro: &Micro, t: usize, count: usize, c_in: usize, c_out: usize) -> FwdPlan {
        FwdPlan::new_mn(micro.mr, micro.nr, t, count, c_in, c_out)
    }

    pub(super) fn new_mn(
        mr: usize,
        nr: usize,
        t: usize,
        count: usize,
        c_in: usize,
        c_out: usize,
    ) -> FwdPlan {
        let co_panels = c_out.div_ceil(mr);
        // Tiles whose transformed input and GEMM output fit the budget (whole c_out) ...
        let fit = BLOCK_BUDGET / (t * (c_in + co_panels * mr));
        let mut nb = (fit / nr).max(1) * nr;
        // ... but no larger than needed for TARGET_TASKS blocks.
        nb = nb.min(count.div_ceil(TARGET_TASKS).div_ceil(nr).max(1) * nr);
        let nblocks = count.div_ceil(nb);
        // Few blocks (small planes, deep layers): split c_out too.
        let ncob_want = TARGET_TASKS.div_ceil(nblocks).min(co_panels).max(1);
        let cobp = co_panels.div_ceil(ncob_want);
        FwdPlan {
            nb,
            nblocks,
            cobp,
            ncob: co_panels.div_ceil(cobp),
        }
    }
}

/// Forward Winograd convolution of geometry `g` (3×3, stride 1) with kernels from `wt(co, ci)`.
/// On a bf16 pair kernel the transformed weights and tiles are rounded to bf16 before the
/// GEMMs (only `benches/bf16_choice.rs` runs this: `--precision bf16` keeps f32 Winograd).
fn conv_core<K: Shape>(micro: &Micro, g: &Conv2dGeom, wt: &Weights, x: &[f32], y: &mut [f32]) {
    let mut u = transform_weights::<K>(micro, g.c_out, g.c_in, wt);
    crate::bf16::pairs::to_pairs(micro, &mut u, g.c_in, crate::bf16::pairs::Operand::A);
    conv_core_u::<K>(micro, g, &u, x, y);
    give_scratch(u);
}

/// [`conv_core`] after the weight transform.
fn conv_core_u<K: Shape>(micro: &Micro, g: &Conv2dGeom, u: &[f32], x: &[f32], y: &mut [f32]) {
    let tl = Tiles::new(g, K::MH, K::MW);
    if tl.count == 0 {
        return;
    }
    // The tiles are the GEMM's columns: on small planes (64 tiles at layer 4, or layer 3 in
    // F4x3) a narrower kernel pads less. Same mr, so `u`'s panels serve both; same bits (every
    // kernel sums each element over K in order).
    let micro = micro.for_columns(tl.count);
    let (mr, nr, t) = (micro.mr, micro.nr, K::T);
    let (c_in, c_out) = (g.c_in, g.c_out);
    let plan = FwdPlan::new(micro, t, tl.count, c_in, c_out);
    let co_panels = c_out.div_ceil(mr);
    let yp = SendPtr(y.as_mut_ptr());
    let isa = micro.isa;

    (0..plan.nblocks * plan.ncob).into_par_iter().for_each_init(
        crate::par::TaskBufs::take,
        |bufs, task| {
            let [v, c] = &mut bufs.0;
            let (blk, cb) = (task / plan.ncob, task % plan.ncob);
            let t0 = blk * plan.nb;
            let nt = plan.nb.min(tl.count - t0);
            let npan = nt.div_ceil(nr);
            let nbr = npan * nr;
            let p0 = cb * plan.cobp;
            let np = plan.cobp.min(co_panels - p0);
            let (vxs, cxs) = (npan * c_in * nr, np * mr * nbr);
            // Every element is written before it is read: the input transform stores every
            // lane of its panels (zeros past the last tile), each C tile is overwritten.
            let v = crate::par::first_n(v, t * vxs);
            let c = crate::par::first_n(c, t * cxs);

            input_block::<K>(isa, &tl, c_in, x, t0, nt, nr, npan, vxs, v);
            crate::bf16::pairs::to_pairs(micro, v, c_in, crate::bf16::pairs::Operand::B);
            let kc = if micro.pairs { c_in.div_ceil(2) } else { c_in };

            for xi in 0..t {
                for jp in 0..npan {
                    for ip in 0..np {
                        // SAFETY: the A panel ((p0+ip)·T + ξ) of `u` holds c_in·mr floats, the
                        // B panel (ξ·npan + jp) of `v` c_in·nr floats, and the C tile (rows
                        // ip·mr.., columns jp·nr.. of the ξ-th np·mr × nbr block) lies in `c`:
                        // all by the sizes set above.
                        unsafe {
                            micro.tile(
                                kc,
                                u.as_ptr().add(((p0 + ip) * t + xi) * c_in * mr),
                                v.as_ptr().add(xi * vxs + jp * c_in * nr),
                                c.as_mut_ptr().add(xi * cxs + ip * mr * nbr + jp * nr),
                                nbr,
                                false,
                            );
                        }
                    }
                }
            }

            let co0 = p0 * mr;
            let co1 = ((p0 + np) * mr).min(c_out);
            output_block::<K>(isa, &tl, c_out, co0, co1, t0, nt, nbr, cxs, c, yp);
        },
    );
}

/// Tile `t`'s input window for the masked loads of the SIMD input transforms: the offset of
/// its top-left element from x's first (possibly in the padding, so possibly negative), the bit
/// mask of its αw columns that lie inside the image (bit `j`: column `j`), and which of its αh
/// rows do.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn window_masks<K: Shape>(tl: &Tiles, c_in: usize, t: usize) -> (isize, u8, [bool; AMAX]) {
    let (ah, aw, h, w) = (K::AH, K::AW, tl.h as isize, tl.w as isize);
    let (img, oy0, ox0) = tl.locate(t);
    let wn = Window::new(tl, ah, aw, oy0, ox0);
    let start = (img * c_in * tl.h * tl.w) as isize + wn.iy0 * w + wn.ix0;
    let cols = (0..aw)
        .filter(|&j| (0..w).contains(&(wn.ix0 + j as isize)))
        .fold(0u8, |m, j| m | 1 << j);
    let rows = std::array::from_fn(|i| i < ah && (0..h).contains(&(wn.iy0 + i as isize)));
    (start, cols, rows)
}

/// [`input_block_body`]'s AVX2 branch on 16 tiles per group ([`simd512`]): the same values in
/// the same places. Returns false, doing nothing, unless `nr` is a multiple of 16 (each group
/// must lie inside one panel).
///
/// # Safety
/// AVX2, FMA, AVX-512F, VL and DQ.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f,avx512vl,avx512dq")]
#[allow(clippy::too_many_arguments)]
unsafe fn input_block16<K: Shape>(
    tl: &Tiles,
    c_in: usize,
    x: &[f32],
    t0: usize,
    nt: usize,
    nr: usize,
    npan: usize,
    xi_stride: usize,
    v: &mut [f32],
) -> bool {
    use simd512::{InGroup16, LANES16};
    if !nr.is_multiple_of(LANES16) {
        return false;
    }
    let ah = K::AH;
    let (h, w) = (tl.h, tl.w);
    let plane = h * w;
    let nbr = npan * nr;
    let groups: Vec<InGroup16> = (0..nbr)
        .step_by(LANES16)
        .map(|j0| {
            let valid = LANES16.min(nt.saturating_sub(j0));
            let mut gr = InGroup16 {
                off: [[0; LANES16]; AMAX],
                mask: [[0; LANES16]; AMAX],
            };
            for l in 0..valid {
                let (start, cols, rows) = window_masks::<K>(tl, c_in, t0 + j0 + l);
                for (i, &inside) in rows.iter().enumerate().take(ah) {
                    gr.off[i][l] = start + (i * w) as isize;
                    if inside {
                        gr.mask[i][l] = cols;
                    }
                }
            }
            gr
        })
        .collect();
    for ci in 0..c_in {
        let base = x.as_ptr().wrapping_add(ci * plane);
        for (gi, gr) in groups.iter().enumerate() {
            let j0 = gi * LANES16;
            let off = (j0 / nr * c_in + ci) * nr + j0 % nr;
            assert!(off + (K::T - 1) * xi_stride + LANES16 <= v.len());
            if ci + 2 < c_in {
                prefetch_group::<K>(base.wrapping_add(2 * plane), gr);
            }
            // SAFETY: AVX-512F, VL, DQ (contract); set mask bits are inside the image planes
            // of x (masks above); the T stores stay inside v (asserted).
            unsafe { simd512::input_group16::<K>(base, gr, v.as_mut_ptr().add(off), xi_stride) };
        }
    }
    true
}

/// Prefetch hints for one group's window rows in the plane at `base`: two channels ahead of
/// the one being transformed. The windows of a training step's input come from memory, not
/// cache, and the loads stalled on them: with the hints a step ran 2–4 % faster on a Zen 5
/// EPYC, inference 4–7 % (`docs/benchmarks.md`). Four tiles span one cache line, so lanes 0, 4,
/// 8 and 12 and the end of lane 15 cover each row's lines.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn prefetch_group<K: Shape>(base: *const f32, gr: &simd512::InGroup16) {
    use core::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
    let hint = |p: *const f32| {
        // SAFETY: SSE is part of x86_64; a prefetch never faults, whatever the address.
        unsafe { _mm_prefetch::<_MM_HINT_T0>(p.cast()) }
    };
    for (off, _) in gr.off.iter().zip(0..K::AH) {
        for k in [0, 4, 8, 12] {
            hint(base.wrapping_offset(off[k]));
        }
        hint(base.wrapping_offset(off[15] + K::AW as isize - 1));
    }
}

isa_dispatch!(input_block => input_block_body(
    tl: &Tiles, c_in: usize, x: &[f32], t0: usize, nt: usize, nr: usize, npan: usize,
    xi_stride: usize, v: &mut [f32],
) or input_block16);

/// Stores the transformed tiles `d` of lanes `j0..j0 + lanes` (channel `ci`) into the block's
/// B panels: `v[ξ · xi_stride + (j / nr · c_in + ci) · nr + j % nr]`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn store_v_block<K: Shape>(
    d: &[[V; AMAX]; AMAX],
    v: &mut [f32],
    whole: bool,
    j0: usize,
    lanes: usize,
    nr: usize,
    c_in: usize,
    ci: usize,
    xi_stride: usize,
) {
    let (aw, t) = (K::AW, K::T);
    if whole {
        let off = (j0 / nr * c_in + ci) * nr + j0 % nr;
        for (i, di) in d.iter().enumerate().take(K::AH) {
            for (jj, dv) in di.iter().enumerate().take(aw) {
                let dst = &mut v[(i * aw + jj) * xi_stride + off..][..LANES];
                // SAFETY: `dst` is LANES floats long (sliced just above).
                unsafe { (dst.as_mut_ptr() as *mut V).write_unaligned(*dv) };
            }
        }
    } else {
        for jt in j0..j0 + lanes {
            let off = (jt / nr * c_in + ci) * nr + jt % nr;
            for xi in 0..t {
                v[xi * xi_stride + off] = d[xi / aw][xi % aw][jt - j0];
            }
        }
    }
}

/// Input transform of tiles `t0 .. t0 + nt` into packed B panels: `V[ξ]` is `npan` panels of
/// `c_in` steps of `nr` tiles, at `((ξ · npan + j / nr) · c_in + ci) · nr + j % nr`. Lanes past
/// `nt` get zeros.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn input_block_body<K: Shape, const S: bool>(
    tl: &Tiles,
    c_in: usize,
    x: &[f32],
    t0: usize,
    nt: usize,
    nr: usize,
    npan: usize,
    xi_stride: usize,
    v: &mut [f32],
) {
    let (ah, aw) = (K::AH, K::AW);
    let (h, w) = (tl.h, tl.w);
    let plane = h * w;
    let nbr = npan * nr;
    #[cfg(target_arch = "x86_64")]
    if S {
        // Channel by channel, then group by group: each plane is read front to back and each
        // panel row of V written in order. Every lane's window rows come straight from x by
        // masked loads (columns outside the image or past α, rows outside it and lanes past
        // the last tile read as zero): no patch copies and no per-lane branches.
        let groups: Vec<simd::InGroup> = (0..nbr)
            .step_by(LANES)
            .map(|j0| {
                let valid = LANES.min(nt.saturating_sub(j0));
                let mut gr = simd::InGroup {
                    off: [[0; LANES]; AMAX],
                    mask: [[[0; LANES]; LANES]; AMAX],
                };
                for l in 0..valid {
                    let (start, bits, rows) = window_masks::<K>(tl, c_in, t0 + j0 + l);
                    let cols: [i32; LANES] = std::array::from_fn(|j| -i32::from(bits >> j & 1));
                    for (i, &inside) in rows.iter().enumerate().take(ah) {
                        gr.off[i][l] = start + (i * w) as isize;
                        if inside {
                            gr.mask[i][l] = cols;
                        }
                    }
                }
                gr
            })
            .collect();
        for ci in 0..c_in {
            let base = x.as_ptr().wrapping_add(ci * plane);
            for (gi, gr) in groups.iter().enumerate() {
                let j0 = gi * LANES;
                let off = (j0 / nr * c_in + ci) * nr + j0 % nr;
                assert!(j0 % nr + LANES <= nr && off + (K::T - 1) * xi_stride + LANES <= v.len());
                // SAFETY: AVX2 + FMA (S); unmasked elements are inside the image planes of x
                // (masks above); the T stores stay inside v (asserted).
                unsafe { simd::input_group::<K>(base, gr, v.as_mut_ptr().add(off), xi_stride) };
            }
        }
        return;
    }
    let zeros = [0.0f32; PATCH];
    let mut patch = [[0.0f32; PATCH]; LANES];
    for j0 in (0..nbr).step_by(LANES) {
        let lanes = LANES.min(nbr - j0);
        let valid = lanes.min(nt.saturating_sub(j0));
        let mut win = [Window::default(); LANES];
        let mut img = [0usize; LANES];
        for l in 0..valid {
            let (i, oy0, ox0) = tl.locate(t0 + j0 + l);
            img[l] = i;
            win[l] = Window::new(tl, ah, aw, oy0, ox0);
        }
        // A chunk inside one panel stores 8 contiguous floats per ξ.
        let whole = lanes == LANES && (j0 % nr) + LANES <= nr;
        for ci in 0..c_in {
            // Windows touching the padding (or whose over-read would pass the end of x) are
            // copied to zero-padded patches first ...
            let mut off = [0usize; LANES];
            let mut direct = [false; LANES];
            for l in 0..valid {
                off[l] = (img[l] * c_in + ci) * plane
                    + (win[l].iy0.max(0) as usize) * w
                    + win[l].ix0.max(0) as usize;
                direct[l] = win[l].interior && off[l] + (ah - 1) * w + LANES <= x.len();
                if !direct[l] {
                    let p = &x[(img[l] * c_in + ci) * plane..][..plane];
                    win[l].fill_patch(p, h, w, ah, aw, &mut patch[l]);
                }
            }
            // ... so that every lane then reads a plain strided αh × αw window.
            let mut src: [&[f32]; LANES] = [&zeros; LANES];
            let mut rs = [aw; LANES];
            for l in 0..valid {
                if direct[l] {
                    src[l] = &x[off[l]..off[l] + (ah - 1) * w + LANES];
                    rs[l] = w;
                } else {
                    src[l] = &patch[l];
                }
            }
            // SAFETY: direct windows are sliced to (αh-1)·w + LANES floats with row stride w;
            // patches and the zero tile hold PATCH = (AMAX-1)·AMAX + LANES floats, stride αw.
            let d = transform::input_2d::<K>(unsafe { load_tiles::<S>(ah, aw, &src, &rs) });
            store_v_block::<K>(&d, v, whole, j0, lanes, nr, c_in, ci, xi_stride);
        }
    }
}

/// [`output_block_body`]'s AVX2 branch (4-wide output tiles) on 16 tiles per group
/// ([`simd512`]): the same values in the same places. Returns false, doing nothing, unless
/// the tiles are 4 wide and `nbr` is a multiple of 16.
///
/// # Safety
/// AVX2, FMA, AVX-512F, VL and DQ; `y` as [`output_block_body`] writes it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f,avx512vl,avx512dq")]
#[allow(clippy::too_many_arguments)]
unsafe fn output_block16<K: Shape>(
    tl: &Tiles,
    c_out: usize,
    co0: usize,
    co1: usize,
    t0: usize,
    nt: usize,
    nbr: usize,
    xi_stride: usize,
    c: &[f32],
    y: SendPtr,
) -> bool {
    use simd512::{OutGroup16, LANES16};
    let (mh, mw) = (K::MH, K::MW);
    if mw != 4 || !nbr.is_multiple_of(LANES16) {
        return false;
    }
    let (oh, ow) = (tl.oh, tl.ow);
    let plane = oh * ow;
    for j0 in (0..nt).step_by(LANES16) {
        let valid = LANES16.min(nt - j0);
        let mut gr = OutGroup16 {
            off: [0; LANES16],
            mask: [[0; LANES16]; 4],
            whole: valid == LANES16,
        };
        for l in 0..valid {
            let (img, oy0, ox0) = tl.locate(t0 + j0 + l);
            gr.off[l] = (img * c_out * plane + oy0 * ow + ox0) as isize;
            gr.whole &= oy0 + mh <= oh && ox0 + mw <= ow;
            let cols = (1u8 << mw.min(ow - ox0)) - 1;
            for r in 0..mh.min(oh - oy0) {
                gr.mask[r][l] = cols;
            }
        }
        assert!(j0 + LANES16 <= nbr && (K::T - 1) * xi_stride + (co1 - co0) * nbr <= c.len());
        for co in co0..co1 {
            let src = c[(co - co0) * nbr + j0..].as_ptr();
            // SAFETY: AVX-512F, VL, DQ (contract); the T reads of 16 floats stay inside c
            // (asserted); set mask bits are outputs inside plane (img, co) of y, which this
            // task alone writes for these tiles (tasks are disjoint tile blocks × channel
            // blocks).
            unsafe {
                simd512::output_group16::<K>(src, xi_stride, y.get().add(co * plane), ow, &gr)
            };
        }
    }
    true
}

isa_dispatch!(output_block => output_block_body(
    tl: &Tiles, c_out: usize, co0: usize, co1: usize, t0: usize, nt: usize, nbr: usize,
    xi_stride: usize, c: &[f32], y: SendPtr,
) or output_block16);

/// Output transform of the GEMM block `c` (`c[(ξ · rows + co - co0) · nbr + j]`) into `y`
/// for channels `co0..co1` and tiles `t0 .. t0 + nt`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn output_block_body<K: Shape, const S: bool>(
    tl: &Tiles,
    c_out: usize,
    co0: usize,
    co1: usize,
    t0: usize,
    nt: usize,
    nbr: usize,
    xi_stride: usize,
    c: &[f32],
    y: SendPtr,
) {
    let (aw, mh, mw) = (K::AW, K::MH, K::MW);
    let (oh, ow) = (tl.oh, tl.ow);
    #[cfg(target_arch = "x86_64")]
    if S && mw == 4 {
        // Groups of LANES tiles: plain 4-float stores where every lane is a whole tile,
        // masked ones (rows and columns past the plane, lanes past nt) elsewhere.
        let plane = oh * ow;
        for j0 in (0..nt).step_by(LANES) {
            let valid = LANES.min(nt - j0);
            let mut gr = simd::OutGroup {
                off: [0; LANES],
                mask: [[[0; 4]; LANES]; 4],
                whole: valid == LANES,
            };
            for l in 0..valid {
                let (img, oy0, ox0) = tl.locate(t0 + j0 + l);
                gr.off[l] = (img * c_out * plane + oy0 * ow + ox0) as isize;
                gr.whole &= oy0 + mh <= oh && ox0 + mw <= ow;
                for r in 0..mh.min(oh - oy0) {
                    for cc in 0..mw.min(ow - ox0) {
                        gr.mask[r][l][cc] = -1;
                    }
                }
            }
            assert!(j0 + LANES <= nbr && (K::T - 1) * xi_stride + (co1 - co0) * nbr <= c.len());
            for co in co0..co1 {
                let src = c[(co - co0) * nbr + j0..].as_ptr();
                // SAFETY: AVX2 + FMA (S); the T reads of 8 floats stay inside c (asserted);
                // unmasked outputs are inside plane (img, co) of y, which this task alone
                // writes for these tiles (tasks are disjoint tile blocks × channel blocks).
                unsafe {
                    simd::output_group4::<K>(src, xi_stride, y.get().add(co * plane), ow, &gr)
                };
            }
        }
        return;
    }
    for j0 in (0..nt).step_by(LANES) {
        let lanes = LANES.min(nt - j0);
        let mut org = [(0usize, 0usize, 0usize); LANES];
        for (l, o) in org.iter_mut().enumerate().take(lanes) {
            *o = tl.locate(t0 + j0 + l);
        }
        for co in co0..co1 {
            let row = (co - co0) * nbr + j0;
            let mut mv = [[Z; AMAX]; AMAX];
            for (i, mi) in mv.iter_mut().enumerate().take(K::AH) {
                for (jj, mij) in mi.iter_mut().enumerate().take(aw) {
                    let src = &c[(i * aw + jj) * xi_stride + row..][..lanes];
                    if lanes == LANES {
                        // SAFETY: `src` is LANES floats long.
                        *mij = unsafe { (src.as_ptr() as *const V).read_unaligned() };
                    } else {
                        for (d, &s) in mij.iter_mut().zip(src) {
                            *d = s;
                        }
                    }
                }
            }
            let out = transform::output_2d::<K>(mv);
            for (l, &(img, oy0, ox0)) in org.iter().enumerate().take(lanes) {
                let base = (img * c_out + co) * oh * ow;
                if oy0 + mh <= oh && ox0 + mw <= ow {
                    // A whole tile: fixed bounds, so the stores unroll.
                    for (r, orow) in out.iter().enumerate().take(mh) {
                        for (cc, ov) in orow.iter().enumerate().take(mw) {
                            // SAFETY: as below, with the whole mh × mw tile inside the plane.
                            unsafe {
                                *y.get().add(base + (oy0 + r) * ow + ox0 + cc) = ov[l];
                            }
                        }
                    }
                    continue;
                }
                for (r, orow) in out.iter().enumerate().take(mh.min(oh - oy0)) {
                    for (cc, ov) in orow.iter().enumerate().take(mw.min(ow - ox0)) {
                        // SAFETY: (img, co, oy0 + r, ox0 + cc) is inside y's [n, c_out, oh, ow]
                        // (bounds above), and this (tile, channel) pair belongs to this task
                        // alone (tasks are disjoint tile blocks × channel blocks).
                        unsafe {
                            *y.get().add(base + (oy0 + r) * ow + ox0 + cc) = ov[l];
                        }
                    }
                }
            }
        }
    }
}
