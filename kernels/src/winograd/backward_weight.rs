//! Backward-weight: `dM = A dY Aᵀ` and `V = Bᵀ d B` per tile, `dU[ξ] = Σ_tiles dM[ξ] V[ξ]ᵀ`
//! and `dW = Gᵀ dU G` (see the module comment of [`super`]).

use super::plan::Plan;
use super::scratch::{give_scratch, take_scratch};
#[cfg(target_arch = "x86_64")]
use super::simd;
use super::tiles::Tile;
use super::tiles::{load_tiles, Padded, Tiles, PATCH};
use super::transform::{self, Shape, AMAX, LANES, V, Z};
use crate::geom::Conv2dGeom;
use crate::micro::Micro;
use crate::par::SendPtr;
use rayon::prelude::*;

/// Float budget of backward-weight's per-chunk `V` and `dM` panels (8 MiB).
pub const BW_CHUNK_BUDGET: usize = 1 << 21;
/// Tiles per backward-weight chunk, at least and at most (4 under Miri, so that its tiny
/// shapes reach the chunked path).
const BW_CHUNK_MIN: usize = if cfg!(miri) { 1 } else { 64 };
const BW_CHUNK_MAX: usize = if cfg!(miri) { 4 } else { 1024 };
/// Backward-weight transform tasks cover this many tiles each.
const BW_TILES_PER_TASK: usize = 4;
/// Floats of one [`bw_one_chunk`] task's dU slab (1.2 MB: well inside a core's L2).
const BW_SLAB_BUDGET: usize = 300_000;
/// Backward-weight keeps one dU per task when dU has at most this many floats (1 MiB) ...
const BW_PRIVATE_DU: usize = 1 << 18;
/// ... over this many fixed tile ranges ...
const BW_PRIVATE_TASKS: usize = 8;
/// ... transformed and multiplied this many tiles at a time (2 under Miri, so that its tiny
/// shapes reach this path).
const BW_SUB_TILES: usize = if cfg!(miri) { 2 } else { 32 };

/// `dw = conv_backward_weight(x, dy)` by Winograd (the exact gradient of the Winograd forward
/// in `w`, which equals the true one in exact arithmetic); `dw` is overwritten.
pub fn backward_weight(g: &Conv2dGeom, tile: Tile, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    Plan::new(Micro::active().for_columns(g.c_in), g, tile).backward_weight(x, dy, dw)
}

impl Plan<'_> {
    /// [`backward_weight`] on this plan's microkernel.
    pub fn backward_weight(&self, x: &[f32], dy: &[f32], dw: &mut [f32]) {
        assert!(
            !self.micro.pairs,
            "winograd: backward-weight has no bf16 pair-kernel path"
        );
        let g = self.g;
        g.check_lens(x.len(), dw.len(), dy.len(), ["x", "dw", "dy"]);
        if dw.is_empty() {
            return;
        }
        if g.n == 0 {
            dw.fill(0.0);
            return;
        }
        by_tile!(self.tile, bw_core(self.micro, g, x, dy, dw))
    }
}

/// The panel shape of a backward-weight call: `[mr, nr, T, c_in panels, c_out panels, c_in
/// and c_out rounded up to whole panels]` (dU is `T · co_r · ci_r` floats).
fn bw_dims<K: Shape>(micro: &Micro, g: &Conv2dGeom) -> [usize; 7] {
    let (mr, nr) = (micro.mr, micro.nr);
    let (ci_pan, co_pan) = (g.c_in.div_ceil(nr), g.c_out.div_ceil(mr));
    [mr, nr, K::T, ci_pan, co_pan, ci_pan * nr, co_pan * mr]
}

/// What every backward-weight scheme reads: the kernel, the geometry, its tiling, the padded
/// input copy and `dy`.
#[derive(Clone, Copy)]
struct BwInputs<'a>(&'a Micro, &'a Conv2dGeom, &'a Tiles, &'a Padded, &'a [f32]);

/// Backward-weight (see the module comment).
fn bw_core<K: Shape>(micro: &Micro, g: &Conv2dGeom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    let c_in = g.c_in;
    let [mr, nr, t, ci_pan, co_pan, ci_r, co_r] = bw_dims::<K>(micro, g);
    let tl = Tiles::new(g, K::MH, K::MW);
    let kt = (BW_CHUNK_BUDGET / (t * (ci_r + co_r))).clamp(BW_CHUNK_MIN, BW_CHUNK_MAX);
    let isa = micro.isa;
    let xp = Padded::new(x, g.n * c_in, &tl, K::AH, K::AW);
    let inputs = BwInputs(micro, g, &tl, &xp, dy);
    if bw_private_pays(t, co_r * ci_r, tl.count) {
        return bw_private::<K>(&inputs, dw);
    }

    if tl.count <= kt {
        return bw_one_chunk::<K>(&inputs, dw);
    }

    // Chunk 0 overwrites dU (accumulate = false); padding rows and columns (stale from an
    // earlier call) are never read by the final transform.
    let mut du = take_scratch(t * co_r * ci_r);
    // Cleared by all workers: as a serial memset per call the 8 MB pair cost 5 % of layers
    // 3-4's backward-weight; cached between calls instead, it added 8-12 MB to a step's peak.
    let mut vp = crate::par::zeroed_par(t * ci_r * kt.min(tl.count));
    let mut mp = crate::par::zeroed_par(t * co_r * kt.min(tl.count));
    for (chunk, t0) in (0..tl.count).step_by(kt).enumerate() {
        let k = kt.min(tl.count - t0);
        bw_chunk_panels::<K>(&inputs, t0, k, &mut vp, &mut mp);
        du[..t * co_r * ci_r]
            .par_chunks_mut(co_r * ci_r)
            .enumerate()
            .for_each(|(xi, d)| {
                let pan = ChunkPanels::new(&mp, &vp, k, co_pan, ci_pan);
                for ip in 0..co_pan {
                    for jp in 0..ci_pan {
                        // SAFETY: the C tile at rows ip·mr, columns jp·nr of dU[ξ] (co_r ×
                        // ci_r, row stride ci_r) lies inside `d`, this task's alone.
                        unsafe {
                            let c = d.as_mut_ptr().add(ip * mr * ci_r + jp * nr);
                            pan.tile(micro, (xi, ip, jp), c, ci_r, chunk > 0);
                        }
                    }
                }
            });
    }

    let dur = &du;
    dw.par_chunks_mut(c_in * 9)
        .enumerate()
        .for_each(|(co, row)| bw_weights_row::<K>(isa, dur, co, co_r, ci_r, c_in, row));
    give_scratch(du);
}

/// A chunk's packed panels as [`bw_tile_body`] writes them, `k` tiles deep: `dM` as A panels
/// over c_out (`co_pan` per ξ) and `V` as B panels over c_in (`ci_pan` per ξ).
struct ChunkPanels<'a> {
    mp: &'a [f32],
    vp: &'a [f32],
    k: usize,
    co_pan: usize,
    ci_pan: usize,
}

impl<'a> ChunkPanels<'a> {
    fn new(mp: &'a [f32], vp: &'a [f32], k: usize, co_pan: usize, ci_pan: usize) -> Self {
        ChunkPanels {
            mp,
            vp,
            k,
            co_pan,
            ci_pan,
        }
    }

    /// One microkernel tile of `dU[ξ]`: `c (+)= dM panel (ξ, ip) · V panel (ξ, jp)ᵀ` over the
    /// chunk's `k` tiles, C at row stride `rsc`.
    ///
    /// # Safety
    /// The panels must hold `T · co_pan · k · mr` and `T · ci_pan · k · nr` floats (`micro`'s
    /// tile shape, as the chunk was written), and `c` must be valid for an `mr × nr` tile at
    /// row stride `rsc` that no other task touches.
    #[inline(always)]
    unsafe fn tile(
        &self,
        micro: &Micro,
        (xi, ip, jp): (usize, usize, usize),
        c: *mut f32,
        rsc: usize,
        accumulate: bool,
    ) {
        let (k, mr, nr) = (self.k, micro.mr, micro.nr);
        micro.tile(
            k,
            self.mp.as_ptr().add((xi * self.co_pan + ip) * k * mr),
            self.vp.as_ptr().add((xi * self.ci_pan + jp) * k * nr),
            c,
            rsc,
            accumulate,
        );
    }
}

/// Writes the packed `V` and `dM` panels of tiles `t0 .. t0 + k` (chunk columns `0..k`, see
/// [`bw_tile_body`]) into `vp` and `mp`, tasks of [`BW_TILES_PER_TASK`] tiles.
fn bw_chunk_panels<K: Shape>(inp: &BwInputs, t0: usize, k: usize, vp: &mut [f32], mp: &mut [f32]) {
    let isa = inp.0.isa;
    let (vpp, mpp) = (SendPtr(vp.as_mut_ptr()), SendPtr(mp.as_mut_ptr()));
    (0..k.div_ceil(BW_TILES_PER_TASK))
        .into_par_iter()
        .for_each(|task| {
            let j1 = ((task + 1) * BW_TILES_PER_TASK).min(k);
            for j in task * BW_TILES_PER_TASK..j1 {
                bw_tile::<K>(isa, inp, t0, j, k, vpp, mpp);
            }
        });
}

/// Backward-weight when all tiles fit one chunk (small planes: layers 3-4 at 64×85, layer 4
/// at 128×171): the chunk's panels are written once, then one task per group of c_out panels
/// ([`bw_group_panels`]) multiplies them into its own rows of dU for every ξ and transforms
/// those rows into dW at once.
/// dU is never held whole (30 · 512 · 528 floats, 32 MB, for F4x3 on layer 4, which raised
/// the step's peak); each task's slab stays in its core's L2. Every dU element is the same
/// single K-ordered microkernel sum as in the chunked path, so the bits are the same.
fn bw_one_chunk<K: Shape>(inp: &BwInputs, dw: &mut [f32]) {
    let BwInputs(micro, g, tl, ..) = *inp;
    let c_in = g.c_in;
    let [mr, nr, t, ci_pan, co_pan, ci_r, co_r] = bw_dims::<K>(micro, g);
    let isa = micro.isa;
    let k = tl.count;
    let mut vp = crate::par::zeroed_par(t * ci_r * k);
    let mut mp = crate::par::zeroed_par(t * co_r * k);
    bw_chunk_panels::<K>(inp, 0, k, &mut vp, &mut mp);
    let (vp, mp) = (&vp, &mp);
    let gp = bw_group_panels(t, mr, ci_r, co_pan);
    let gm = gp * mr;
    dw.par_chunks_mut(gm * c_in * 9).enumerate().for_each_init(
        Vec::new,
        |slab: &mut Vec<f32>, (gi, rows)| {
            // This group's dU rows for every ξ: slab[(ξ · gm + r) · ci_r + ci]. Every
            // element is overwritten (accumulate = false) before it is read.
            slab.resize(t * gm * ci_r, 0.0);
            let p0 = gi * gp;
            let np = gp.min(co_pan - p0);
            let pan = ChunkPanels::new(mp, vp, k, co_pan, ci_pan);
            for xi in 0..t {
                for jp in 0..ci_pan {
                    // One B panel, in L1, against the group's A panels.
                    for ip in 0..np {
                        // SAFETY: the C tile at rows ξ·gm + ip·mr.., columns jp·nr.. of the
                        // slab (row stride ci_r) lies in it.
                        unsafe {
                            let c = slab.as_mut_ptr().add((xi * gm + ip * mr) * ci_r + jp * nr);
                            pan.tile(micro, (xi, p0 + ip, jp), c, ci_r, false);
                        }
                    }
                }
            }
            let sl = &slab[..];
            for (r, row) in rows.chunks_mut(c_in * 9).enumerate() {
                bw_weights_row::<K>(isa, sl, r, gm, ci_r, c_in, row);
            }
        },
    );
}

/// c_out panels per task of [`bw_one_chunk`]. Each task reads every transformed input panel
/// once, so grouping panels cuts that traffic: one panel per task read the 4 MB of panels 16
/// times on layer 2 at 64×85 (13 % of the call, measured), whose panels do not fit L2. Up to
/// 4 panels, while the task's dU slab (`t` points × the group's rows × `ci_r`) stays within
/// [`BW_SLAB_BUDGET`] (layer 4's F2x3 slab at 4 panels ran slower than at 2).
fn bw_group_panels(t: usize, mr: usize, ci_r: usize, co_pan: usize) -> usize {
    (1..=4)
        .rev()
        .find(|&gp| gp == 1 || t * gp * mr * ci_r <= BW_SLAB_BUDGET)
        .unwrap_or(1)
        .min(co_pan.max(1))
}

/// Whether backward-weight takes [`bw_private`]: dU (`t` transform points of `cc` padded
/// channel pairs) small enough to keep one per task, and enough tiles that every task range
/// holds a sub-chunk (only measured to pay on layer 1; layer 2's 2.6 MB dU did not).
pub(super) fn bw_private_pays(t: usize, cc: usize, tiles: usize) -> bool {
    t * cc <= BW_PRIVATE_DU && tiles >= BW_PRIVATE_TASKS * BW_SUB_TILES
}

/// Backward-weight for few channels and many tiles (layer 1): the shared-chunk scheme above
/// writes 2.25× the input and dy as transformed panels per call, which on layer 1 leave the
/// cache and come back for the GEMM (measured: two thirds of the call in the transforms).
/// Here each of [`BW_PRIVATE_TASKS`] fixed tile ranges transforms [`BW_SUB_TILES`] tiles at a
/// time into panels that stay in its core's L2 and multiplies them at once into its own dU;
/// the task dUs are then summed in task order. The partition depends on the geometry only, so
/// the bits do not depend on the thread count.
fn bw_private<K: Shape>(inp: &BwInputs, dw: &mut [f32]) {
    let BwInputs(micro, g, tl, ..) = *inp;
    let c_in = g.c_in;
    let [mr, nr, t, ci_pan, co_pan, ci_r, co_r] = bw_dims::<K>(micro, g);
    let isa = micro.isa;
    let du_len = t * co_r * ci_r;
    let per = tl.count.div_ceil(BW_PRIVATE_TASKS);
    // Every part is overwritten by its first sub-chunk (each range holds at least one tile:
    // bw_core asks for count ≥ tasks · sub-tiles), so stale scratch contents never show.
    let mut parts = take_scratch(BW_PRIVATE_TASKS * du_len);
    parts[..BW_PRIVATE_TASKS * du_len]
        .par_chunks_mut(du_len)
        .enumerate()
        .for_each_init(
            || (Vec::new(), Vec::new()),
            |(vp, mp): &mut (Vec<f32>, Vec<f32>), (p, dup)| {
                vp.resize(t * ci_r * BW_SUB_TILES, 0.0);
                mp.resize(t * co_r * BW_SUB_TILES, 0.0);
                let (a0, a1) = (p * per, ((p + 1) * per).min(tl.count));
                for (si, s0) in (a0..a1).step_by(BW_SUB_TILES).enumerate() {
                    let k = BW_SUB_TILES.min(a1 - s0);
                    let (vpp, mpp) = (SendPtr(vp.as_mut_ptr()), SendPtr(mp.as_mut_ptr()));
                    for j in 0..k {
                        bw_tile::<K>(isa, inp, s0, j, k, vpp, mpp);
                    }
                    let pan = ChunkPanels::new(mp, vp, k, co_pan, ci_pan);
                    for xi in 0..t {
                        for jp in 0..ci_pan {
                            for ip in 0..co_pan {
                                // SAFETY: the C tile at rows ip·mr, columns jp·nr of this
                                // part's dU[ξ] lies in `dup`.
                                unsafe {
                                    let c = dup.as_mut_ptr();
                                    let c = c.add(xi * co_r * ci_r + ip * mr * ci_r + jp * nr);
                                    pan.tile(micro, (xi, ip, jp), c, ci_r, si > 0);
                                }
                            }
                        }
                    }
                }
            },
        );
    // dU = Σ parts in task order, then dW from dU as in bw_core.
    let mut du = vec![0.0f32; du_len];
    let pr = &parts;
    du.par_chunks_mut(co_r * ci_r)
        .enumerate()
        .for_each(|(xi, d)| {
            let off = xi * co_r * ci_r;
            d.copy_from_slice(&pr[off..off + d.len()]);
            for p in 1..BW_PRIVATE_TASKS {
                for (o, &v) in d.iter_mut().zip(&pr[p * du_len + off..][..co_r * ci_r]) {
                    *o += v;
                }
            }
        });
    give_scratch(parts);
    let dur = &du;
    dw.par_chunks_mut(c_in * 9)
        .enumerate()
        .for_each(|(co, row)| bw_weights_row::<K>(isa, dur, co, co_r, ci_r, c_in, row));
}

isa_dispatch!(bw_weights_row => bw_weights_row_body(
    du: &[f32], co: usize, co_r: usize, ci_r: usize, c_in: usize, row: &mut [f32],
));

/// `dW[co, ci] = Gᵀ dU[·, co, ci] G` for all `ci` (lanes over consecutive `ci`).
#[inline(always)]
fn bw_weights_row_body<K: Shape, const S: bool>(
    du: &[f32],
    co: usize,
    co_r: usize,
    ci_r: usize,
    c_in: usize,
    row: &mut [f32],
) {
    let aw = K::AW;
    for c0 in (0..c_in).step_by(LANES) {
        let lanes = LANES.min(c_in - c0);
        let mut u = [[Z; AMAX]; AMAX];
        for (i, ui) in u.iter_mut().enumerate().take(K::AH) {
            for (j, uij) in ui.iter_mut().enumerate().take(aw) {
                let src = &du[((i * aw + j) * co_r + co) * ci_r + c0..][..lanes];
                if lanes == LANES {
                    // SAFETY: `src` is LANES floats long.
                    *uij = unsafe { (src.as_ptr() as *const V).read_unaligned() };
                } else {
                    for (d, &s) in uij.iter_mut().zip(src) {
                        *d = s;
                    }
                }
            }
        }
        let gk = transform::weight_adjoint_2d::<K>(u);
        for l in 0..lanes {
            let dst = &mut row[(c0 + l) * 9..(c0 + l) * 9 + 9];
            for (k, o) in dst.iter_mut().enumerate() {
                *o = gk[k / 3][k % 3][l];
            }
        }
    }
}

isa_dispatch!(bw_tile => bw_tile_body(
    inp: &BwInputs, t0: usize, j: usize, k: usize, vp: SendPtr, mp: SendPtr,
) or bw_tile16);

/// Gathers the rh × rw dy tile of 8 channel planes into lane vectors (lanes past `lanes`
/// zero).
#[inline(always)]
fn bw_gather_dy(
    yv: &mut [[V; AMAX]; AMAX],
    planes: &[&[f32]; LANES],
    rh: usize,
    rw: usize,
    ow: usize,
    lanes: usize,
) {
    for (r, yr) in yv.iter_mut().enumerate().take(rh) {
        for (cc, yrc) in yr.iter_mut().enumerate().take(rw) {
            *yrc = std::array::from_fn(|l| planes[l][r * ow + cc]);
            // Lanes past c_out read a duplicate of the last channel: zero them.
            for v in yrc.iter_mut().skip(lanes) {
                *v = 0.0;
            }
        }
    }
}

/// Backward-weight transforms of tile `t0 + j` (chunk column `j` of `k`): `V = Bᵀ d B` of every
/// input channel into B panels over c_in (`vp[((ξ · ci_pan + ci / nr) · k + j) · nr + ci % nr]`)
/// and `dM = A dY Aᵀ` of every output channel into A panels over c_out
/// (`mp[((ξ · co_pan + co / mr) · k + j) · mr + co % mr]`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn bw_tile_body<K: Shape, const S: bool>(
    inp: &BwInputs,
    t0: usize,
    j: usize,
    k: usize,
    vp: SendPtr,
    mp: SendPtr,
) {
    let BwInputs(micro, g, tl, xp, dy) = *inp;
    let (c_in, c_out, mr, nr) = (g.c_in, g.c_out, micro.mr, micro.nr);
    let (img, oy0, ox0) = tl.locate(t0 + j);
    let base = xp.window(img * c_in, oy0, ox0);
    bw_tile_input::<K, S>(c_in, xp, base, ChunkColumn(vp, nr, j, k), 0);
    bw_tile_output::<K, S>(tl, c_out, dy, (img, oy0, ox0), ChunkColumn(mp, mr, j, k));
}

/// [`bw_tile_body`]'s AVX2 branch with the input channels of whole groups of 16 transformed
/// at once ([`super::simd512`], lane = channel): the same values in the same places. Returns
/// false, doing nothing, unless `nr` is a multiple of 16 (each group must lie inside one
/// panel). Backward-weight ran 1.03–1.13× faster so on ResNet34's F4 layers and 1.00–1.02× on
/// F2 (`benches/winograd_lanes.rs`, the two builds alternated call by call).
///
/// # Safety
/// AVX2, FMA, AVX-512F, VL and DQ.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,avx512f,avx512vl,avx512dq")]
#[allow(clippy::too_many_arguments)]
unsafe fn bw_tile16<K: Shape>(
    inp: &BwInputs,
    t0: usize,
    j: usize,
    k: usize,
    vp: SendPtr,
    mp: SendPtr,
) -> bool {
    use super::simd512::{input_group16, InGroup16, LANES16};
    let BwInputs(micro, g, tl, xp, dy) = *inp;
    let (c_in, c_out, mr, nr) = (g.c_in, g.c_out, micro.mr, micro.nr);
    if !nr.is_multiple_of(LANES16) {
        return false;
    }
    let (img, oy0, ox0) = tl.locate(t0 + j);
    let base = xp.window(img * c_in, oy0, ox0);
    let (ah, aw) = (K::AH, K::AW);
    let pl = xp.hp * xp.wp;
    // Lane l reads channel c0 + l, every window row whole: one table for every group.
    let mut gr = InGroup16 {
        off: [[0; LANES16]; AMAX],
        mask: [[0; LANES16]; AMAX],
    };
    for i in 0..ah {
        for l in 0..LANES16 {
            gr.off[i][l] = (l * pl + i * xp.wp) as isize;
            gr.mask[i][l] = ((1u32 << aw) - 1) as u8;
        }
    }
    let xi_step = c_in.div_ceil(nr) * k * nr;
    let full = c_in / LANES16 * LANES16;
    for c0 in (0..full).step_by(LANES16) {
        let start = base + c0 * pl;
        // The last lane's window, inside the padded copy (the masked loads read aw floats).
        let _ = xp.rows(start + (LANES16 - 1) * pl, ah);
        let off = (c0 / nr * k + j) * nr + c0 % nr;
        // SAFETY: AVX-512F, VL, DQ (contract); every lane's αh rows of αw floats lie in the
        // padded copy (checked above for the last lane, the others precede it); the T
        // vectors of 16 at `off` + ξ·xi_step are (ξ, panel, column j, lanes c0 % nr ..) of
        // the chunk's packed V inside `vp` (t · ci_r · k floats; nr a multiple of 16, so the
        // group lies in one panel), which tile j owns.
        unsafe { input_group16::<K>(xp.data.as_ptr().add(start), &gr, vp.get().add(off), xi_step) };
    }
    bw_tile_input::<K, true>(c_in, xp, base, ChunkColumn(vp, nr, j, k), full);
    // dM stays on 8 channels at once: 16 (two A panels per group) timed no faster.
    bw_tile_output::<K, true>(tl, c_out, dy, (img, oy0, ox0), ChunkColumn(mp, mr, j, k));
    true
}

/// Where one tile's transforms go: `(panels, w, j, k)` is column `j` of a chunk `k` tiles
/// deep, in the packed panels `w` channels wide behind `panels` (V's B panels with `w = nr`,
/// dM's A panels with `w = mr`).
#[derive(Clone, Copy)]
struct ChunkColumn(SendPtr, usize, usize, usize);

/// The `V` half of [`bw_tile_body`]: the window of every input channel from `from` on
/// (channel 0's at `base` in the padded copy) into chunk column `j` of the B panels in `vp`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn bw_tile_input<K: Shape, const S: bool>(
    c_in: usize,
    xp: &Padded,
    base: usize,
    col: ChunkColumn,
    from: usize,
) {
    let ChunkColumn(_, nr, _, k) = col;
    let (ah, aw) = (K::AH, K::AW);
    let ci_pan = c_in.div_ceil(nr);
    let pl = xp.hp * xp.wp;
    let zeros = [0.0f32; PATCH];
    #[cfg(target_arch = "x86_64")]
    let whole_in = if S {
        // SAFETY: S is true only inside the AVX2 + FMA dispatch.
        unsafe { bw_input_groups::<K>(c_in, xp, base, col, from) }
    } else {
        from
    };
    #[cfg(not(target_arch = "x86_64"))]
    let whole_in = from;
    for c0 in (whole_in..c_in).step_by(LANES) {
        let lanes = LANES.min(c_in - c0);
        let mut src: [&[f32]; LANES] = [&zeros; LANES];
        let mut rs = [aw; LANES];
        for l in 0..lanes {
            src[l] = xp.rows(base + (c0 + l) * pl, ah);
            rs[l] = xp.wp;
        }
        // SAFETY: windows are sliced to (αh-1)·wp + LANES floats with row stride wp; the zero
        // tile holds PATCH = (AMAX-1)·AMAX + LANES floats, stride αw.
        let d = transform::input_2d::<K>(unsafe { load_tiles::<S>(ah, aw, &src, &rs) });
        // SAFETY: (ξ, panel, column j, lanes) of the chunk's packed V lie inside `vp`
        // (t · ci_r · k floats); tile j belongs to this task alone.
        unsafe { store_column::<K>(&d, col, (c0, lanes), ci_pan * k * nr) };
    }
}

/// The AVX2 part of [`bw_tile_input`]: the channels of whole groups of 8 from `from` (a
/// multiple of 8) on, straight from the padded copy by register transposes; returns the end of
/// the channels it transformed.
///
/// # Safety
/// The CPU must support AVX2 and FMA (callers run inside the AVX2 + FMA dispatch).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn bw_input_groups<K: Shape>(
    c_in: usize,
    xp: &Padded,
    base: usize,
    col: ChunkColumn,
    from: usize,
) -> usize {
    let ChunkColumn(vp, nr, j, k) = col;
    let (ah, aw) = (K::AH, K::AW);
    let ci_pan = c_in.div_ceil(nr);
    let pl = xp.hp * xp.wp;
    // Lane l reads channel c0 + l: one offset table for every group of 8 channels.
    let mut gr = simd::InGroup {
        off: [[0; LANES]; AMAX],
        mask: [[[0; LANES]; LANES]; AMAX],
    };
    for i in 0..ah {
        for l in 0..LANES {
            gr.off[i][l] = (l * pl + i * xp.wp) as isize;
            gr.mask[i][l][..aw].fill(-1);
        }
    }
    let xi_step = ci_pan * k * nr;
    let full = c_in / LANES * LANES;
    debug_assert!(from.is_multiple_of(LANES) && from <= full);
    for c0 in (from..full).step_by(LANES) {
        let start = base + c0 * pl;
        // The last lane's window with its over-read, inside the padded copy.
        let _ = xp.rows(start + (LANES - 1) * pl, ah);
        debug_assert!(c0 % nr + LANES <= nr);
        let off = (c0 / nr * k + j) * nr + c0 % nr;
        // SAFETY: AVX2 + FMA (contract); every lane's αh rows of 8 floats lie in the padded
        // copy (checked just above for the last lane, the others precede it); the T
        // vectors at `off` + ξ·xi_step are (ξ, panel, column j, lanes c0 % nr ..) of the
        // chunk's packed V inside `vp` (t · ci_r · k floats), which tile j owns.
        unsafe {
            simd::input_group::<K>(xp.data.as_ptr().add(start), &gr, vp.get().add(off), xi_step)
        };
    }
    full
}

/// The `dM` half of [`bw_tile_body`]: `dM = A dY Aᵀ` of every output channel of the tile at
/// (`img`, `oy0`, `ox0`) into chunk column `j` of the A panels in `mp`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn bw_tile_output<K: Shape, const S: bool>(
    tl: &Tiles,
    c_out: usize,
    dy: &[f32],
    (img, oy0, ox0): (usize, usize, usize),
    col: ChunkColumn,
) {
    let ChunkColumn(_, mr, _, k) = col;
    let (mh, mw) = (K::MH, K::MW);
    let co_pan = c_out.div_ceil(mr);
    let (oh, ow) = (tl.oh, tl.ow);
    let (rh, rw) = (mh.min(oh - oy0), mw.min(ow - ox0));
    #[cfg(target_arch = "x86_64")]
    let whole_out = if S && mw <= 4 && mr.is_multiple_of(LANES) {
        // SAFETY: S is true only inside the AVX2 + FMA dispatch.
        unsafe { bw_output_groups::<K>(tl, c_out, dy, (img, oy0, ox0), col) }
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let whole_out = 0;
    for o0 in (whole_out..c_out).step_by(LANES) {
        let lanes = LANES.min(c_out - o0);
        let base = (img * c_out + o0) * oh * ow + oy0 * ow + ox0;
        let mut yv = [[Z; AMAX]; AMAX];
        // Outputs past the plane were dropped by the forward: their gradient is zero.
        let planes: [&[f32]; LANES] = std::array::from_fn(|l| {
            let o = base + l.min(lanes - 1) * oh * ow;
            &dy[o..o + (rh - 1) * ow + rw]
        });
        #[cfg(target_arch = "x86_64")]
        if S && mw == 4 && rh == mh && rw == 4 && lanes == LANES {
            for (r, yr) in yv.iter_mut().enumerate().take(mh) {
                let src: [*const f32; LANES] =
                    std::array::from_fn(|l| planes[l][r * ow..][..4].as_ptr());
                // SAFETY: inside the AVX2 + FMA dispatch (S); each pointer has 4 floats.
                let cols = unsafe { simd::load_rows4(&src) };
                yr[..4].copy_from_slice(&cols);
            }
        } else {
            bw_gather_dy(&mut yv, &planes, rh, rw, ow, lanes);
        }
        #[cfg(not(target_arch = "x86_64"))]
        bw_gather_dy(&mut yv, &planes, rh, rw, ow, lanes);
        let dm = transform::output_adjoint_2d::<K>(yv);
        // SAFETY: (ξ, panel, column j, lanes) of the chunk's packed dM lie inside `mp`
        // (t · co_r · k floats); tile j belongs to this task alone.
        unsafe { store_column::<K>(&dm, col, (o0, lanes), co_pan * k * mr) };
    }
}

/// The AVX2 part of [`bw_tile_output`] for tiles up to 4 wide and `mr` a multiple of 8: the
/// output channels of whole groups of 8 by masked loads and register transposes (for 2- and
/// 3-wide tiles the element loads it replaced compiled to one gather per element on the
/// AVX-512 path); returns how many channels it transformed.
///
/// # Safety
/// The CPU must support AVX2 and FMA (callers run inside the AVX2 + FMA dispatch).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn bw_output_groups<K: Shape>(
    tl: &Tiles,
    c_out: usize,
    dy: &[f32],
    (img, oy0, ox0): (usize, usize, usize),
    col: ChunkColumn,
) -> usize {
    let ChunkColumn(mp, mr, j, k) = col;
    let co_pan = c_out.div_ceil(mr);
    let (oh, ow) = (tl.oh, tl.ow);
    let (rh, rw) = (K::MH.min(oh - oy0), K::MW.min(ow - ox0));
    // Rows and columns past the plane masked off (their gradient is zero).
    let mut mask = [[[0i32; 4]; LANES]; 4];
    for mr_ in mask.iter_mut().take(rh) {
        for ml in mr_.iter_mut() {
            ml[..rw].fill(-1);
        }
    }
    let xi_step = co_pan * k * mr;
    let full = c_out / LANES * LANES;
    for o0 in (0..full).step_by(LANES) {
        let base = (img * c_out + o0) * oh * ow + oy0 * ow + ox0;
        // The last lane's last row read, inside dy.
        let _ = &dy[base + (LANES - 1) * oh * ow + (rh - 1) * ow..][..rw];
        let src: [*const f32; LANES] = std::array::from_fn(|l| dy[base + l * oh * ow..].as_ptr());
        let off = (o0 / mr * k + j) * mr + o0 % mr;
        // SAFETY: AVX2 + FMA (contract); the unmasked rh × rw elements of each lane lie in dy
        // (checked above for the last lane); the T vectors at `off` + ξ·xi_step are
        // (ξ, panel, column j, lanes o0 % mr ..) of the chunk's packed dM inside `mp`
        // (mr is a multiple of 8, so the 8 lanes are in one panel), which tile j owns.
        unsafe { simd::adjoint_group4::<K>(&src, ow, &mask, mp.get().add(off), xi_step) };
    }
    full
}

/// Stores the transformed values `d` of chunk column `j` (of `k`), one lane per channel
/// `c0 + l` for `l < lanes`, into packed panels `w` channels wide (B panels over c_in with
/// `w = nr`, A panels over c_out with `w = mr`): channel `c`'s value for ξ goes to
/// `ξ · xi_step + (c / w · k + j) · w + c % w`.
///
/// # Safety
/// Every such float must lie inside the buffer behind `dst`, and no other task may touch it.
#[inline(always)]
unsafe fn store_column<K: Shape>(
    d: &[[V; AMAX]; AMAX],
    col: ChunkColumn,
    (c0, lanes): (usize, usize),
    xi_step: usize,
) {
    let ChunkColumn(dst, w, j, k) = col;
    let (ah, aw) = (K::AH, K::AW);
    let whole = lanes == LANES && (c0 % w) + LANES <= w;
    // Lanes in the first panel when all 8 fit in it and the next one (else 0).
    let first = w - c0 % w;
    let split = if !whole && lanes == LANES && first < LANES && LANES - first <= w {
        first
    } else {
        0
    };
    let lane_off: [usize; LANES] = std::array::from_fn(|l| {
        let c = c0 + l.min(lanes - 1);
        (c / w * k + j) * w + c % w
    });
    for (xi, dv) in d
        .iter()
        .take(ah)
        .flat_map(|r| r.iter().take(aw))
        .enumerate()
    {
        if whole {
            // SAFETY: the LANES floats at `lane_off[0]` + ξ·xi_step are (ξ, panel, column
            // j, lanes c0 % w ..) of the panels behind `dst` (contract).
            unsafe { (dst.get().add(xi * xi_step + lane_off[0]) as *mut V).write_unaligned(*dv) };
        } else if split > 0 {
            // The 8 lanes straddle two panels (AVX2's mr = 6): two contiguous runs, each
            // one fixed-size move.
            // SAFETY: as above; lanes 0..split are contiguous from lane_off[0], lanes
            // split..8 from lane_off[split] (each inside one panel).
            unsafe {
                store_run(dst.get().add(xi * xi_step + lane_off[0]), &dv[..split]);
                store_run(dst.get().add(xi * xi_step + lane_off[split]), &dv[split..]);
            }
        } else {
            for (l, &val) in dv.iter().enumerate().take(lanes) {
                // SAFETY: as above, one lane.
                unsafe { *dst.get().add(xi * xi_step + lane_off[l]) = val };
            }
        }
    }
}

/// Writes `src` (2, 4 or 6 floats as one move; other lengths float by float) to `dst`.
///
/// # Safety
/// `dst` must be writable for `src.len()` floats.
#[inline(always)]
unsafe fn store_run(dst: *mut f32, src: &[f32]) {
    match src.len() {
        2 => (dst as *mut [f32; 2]).write_unaligned([src[0], src[1]]),
        4 => (dst as *mut [f32; 4]).write_unaligned([src[0], src[1], src[2], src[3]]),
        6 => {
            (dst as *mut [f32; 6]).write_unaligned([src[0], src[1], src[2], src[3], src[4], src[5]])
        }
        _ => {
            for (t, &v) in src.iter().enumerate() {
                *dst.add(t) = v;
            }
        }
    }
}
