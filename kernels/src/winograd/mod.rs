//! Winograd convolution for 3×3, stride-1 layers: forward, backward-data and backward-weight.
//!
//! Tiles: F(2×2,3×3) (points 0, ±1, ∞; 16 transformed values per tile, 2.25× fewer multiplies
//! than direct), F(4×4,3×3) (points 0, ±1, ±2, ∞; 36 values, 4× fewer) and the rectangular
//! F(2×3,3×3) and F(4×3,3×3) (F(3,3) along columns, points 0, ±1, 2, ∞; 20 and 30 values),
//! which cover planes 3 or 6 wide (ResNet34's layers 3-4 at 64×85, layer 4 at 128×171) without
//! computing outputs past the plane. See [`transform`] for the matrices. Output tiles cover the output plane from its top-left corner; tiles that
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

#[cfg(target_arch = "x86_64")]
mod simd;
mod transform;

use crate::micro::{Isa, Micro};
use crate::Conv2dGeom;
use rayon::prelude::*;
use std::sync::Mutex;
use transform::{Shape, Tile2, AMAX, F2, F3, F4, LANES, V, Z};

/// Output tile size of the Winograd algorithm (rows × columns).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Tile {
    /// F(2×2, 3×3): 4×4 input tiles, 16 GEMMs.
    F2,
    /// F(4×4, 3×3): 6×6 input tiles, 36 GEMMs.
    F4,
    /// F(2×3, 3×3): 4×5 input tiles, 20 GEMMs (a 2×3 plane in one tile).
    F2x3,
    /// F(4×3, 3×3): 6×5 input tiles, 30 GEMMs (a 4×6 plane in two).
    F4x3,
}

type S2 = Tile2<F2, F2>;
type S4 = Tile2<F4, F4>;
type S2x3 = Tile2<F2, F3>;
type S4x3 = Tile2<F4, F3>;

/// Runs `$f::<S>($args)` for the [`Shape`] of `$tile`.
macro_rules! by_tile {
    ($tile:expr, $f:ident ($($arg:expr),* $(,)?)) => {
        match $tile {
            Tile::F2 => $f::<S2>($($arg),*),
            Tile::F4 => $f::<S4>($($arg),*),
            Tile::F2x3 => $f::<S2x3>($($arg),*),
            Tile::F4x3 => $f::<S4x3>($($arg),*),
        }
    };
}

impl Tile {
    /// Every tile, for tests and the chooser.
    pub const ALL: [Tile; 4] = [Tile::F2, Tile::F4, Tile::F2x3, Tile::F4x3];

    /// Output tile rows and columns.
    pub fn m(self) -> (usize, usize) {
        match self {
            Tile::F2 => (2, 2),
            Tile::F4 => (4, 4),
            Tile::F2x3 => (2, 3),
            Tile::F4x3 => (4, 3),
        }
    }

    /// Input tile rows and columns, `m + 2` each.
    pub fn alpha(self) -> (usize, usize) {
        let (mh, mw) = self.m();
        (mh + 2, mw + 2)
    }

    /// Transformed values per tile, `αh · αw`.
    pub fn points(self) -> usize {
        let (ah, aw) = self.alpha();
        ah * aw
    }

    /// Output tiles covering an `oh × ow` plane.
    pub fn count(self, oh: usize, ow: usize) -> usize {
        let (mh, mw) = self.m();
        oh.div_ceil(mh) * ow.div_ceil(mw)
    }
}

/// Which of the three convolution kernels a choice is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Pass {
    Forward,
    BackwardData,
    BackwardWeight,
    /// The forward from weights transformed once and reused ([`prepare_forward_scaled`],
    /// inference): modelled without the weight transform.
    Inference,
}

/// Float budget of one forward task's transformed-input block plus GEMM-output block (1 MiB,
/// below a core's L2), which bounds how many tiles a block holds.
pub const BLOCK_BUDGET: usize = 1 << 18;
/// Float budget of backward-weight's per-chunk `V` and `dM` panels (8 MiB).
pub const BW_CHUNK_BUDGET: usize = 1 << 21;
/// Tiles per backward-weight chunk, at least and at most (4 under Miri, so that its tiny
/// shapes reach the chunked path).
const BW_CHUNK_MIN: usize = if cfg!(miri) { 1 } else { 64 };
const BW_CHUNK_MAX: usize = if cfg!(miri) { 4 } else { 1024 };
/// Forward / backward-data aim for at least this many tasks (fixed, not the thread count).
/// Splitting c_out repeats the input transform per c_out block, so this stays small.
const TARGET_TASKS: usize = 4;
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

/// Whether the Winograd kernels handle `g`: a 3×3 kernel, stride 1, padding at most 2 on each
/// side (backward-data pads `dy` by `2 - p`), and at least one output pixel.
pub fn supports(g: &Conv2dGeom) -> bool {
    g.kh == 3
        && g.kw == 3
        && g.sh == 1
        && g.sw == 1
        && g.ph <= 2
        && g.pw <= 2
        && g.h + 2 * g.ph >= 3
        && g.w + 2 * g.pw >= 3
}

/// `y = conv(x, w)` by Winograd; `y` is overwritten. Panics unless [`supports`]`(g)`.
pub fn forward(g: &Conv2dGeom, tile: Tile, x: &[f32], w: &[f32], y: &mut [f32]) {
    forward_with(Micro::active(), g, tile, x, w, y)
}

/// [`forward`] with the kernel of output channel `co` scaled by `scale[co]`: the same bits as
/// [`forward`] on the weights `w[co, ..] * scale[co]`, without writing them out.
pub fn forward_scaled(
    micro: &Micro,
    g: &Conv2dGeom,
    tile: Tile,
    x: &[f32],
    w: &[f32],
    scale: &[f32],
    y: &mut [f32],
) {
    assert!(supports(g), "winograd: unsupported geometry {g:?}");
    g.check_lens(x.len(), w.len(), y.len(), ["x", "w", "y"]);
    assert_eq!(
        scale.len(),
        g.c_out,
        "winograd: one scale per output channel"
    );
    if y.is_empty() {
        return;
    }
    let wt = Weights {
        w,
        stored_c_in: g.c_in,
        flipped: false,
        scale: Some(scale),
    };
    by_tile!(tile, conv_core(micro, g, &wt, x, y))
}

/// [`forward`] on an explicit microkernel (the tests run every path the CPU has).
pub fn forward_with(
    micro: &Micro,
    g: &Conv2dGeom,
    tile: Tile,
    x: &[f32],
    w: &[f32],
    y: &mut [f32],
) {
    assert!(supports(g), "winograd: unsupported geometry {g:?}");
    g.check_lens(x.len(), w.len(), y.len(), ["x", "w", "y"]);
    if y.is_empty() {
        return;
    }
    let wt = Weights {
        w,
        stored_c_in: g.c_in,
        flipped: false,
        scale: None,
    };
    by_tile!(tile, conv_core(micro, g, &wt, x, y))
}

/// `dx = conv_backward_data(dy, w)` by Winograd; `dx` is overwritten.
pub fn backward_data(g: &Conv2dGeom, tile: Tile, dy: &[f32], w: &[f32], dx: &mut [f32]) {
    backward_data_with(Micro::active(), g, tile, dy, w, dx)
}

/// [`backward_data`] on an explicit microkernel.
pub fn backward_data_with(
    micro: &Micro,
    g: &Conv2dGeom,
    tile: Tile,
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
) {
    assert!(supports(g), "winograd: unsupported geometry {g:?}");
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
    by_tile!(tile, conv_core(micro, &gt, &wt, dy, dx))
}

/// `dw = conv_backward_weight(x, dy)` by Winograd (the exact gradient of the Winograd forward
/// in `w`, which equals the true one in exact arithmetic); `dw` is overwritten.
pub fn backward_weight(g: &Conv2dGeom, tile: Tile, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    backward_weight_with(Micro::active().for_columns(g.c_in), g, tile, x, dy, dw)
}

/// [`backward_weight`] on an explicit microkernel.
pub fn backward_weight_with(
    micro: &Micro,
    g: &Conv2dGeom,
    tile: Tile,
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
) {
    assert!(supports(g), "winograd: unsupported geometry {g:?}");
    g.check_lens(x.len(), dw.len(), dy.len(), ["x", "dw", "dy"]);
    if dw.is_empty() {
        return;
    }
    if g.n == 0 {
        dw.fill(0.0);
        return;
    }
    by_tile!(tile, bw_core(micro, g, x, dy, dw))
}

/// A `*mut f32` that may cross threads; only dereferenced on elements that one task owns.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: every use writes elements no other task touches (see each use).
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    // A method, so that closures capture the Sync wrapper rather than the raw field.
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// The one cached large buffer (`U` or `dU`): the page faults of a fresh 17–38 MB allocation
/// per call measured as a large share of the weight transform. Holds at most one layer's
/// buffer (the largest seen); a call that finds it taken (concurrent convolutions) allocates.
static SCRATCH: Mutex<Vec<f32>> = Mutex::new(Vec::new());

/// Buffers up to this many floats (12 MiB) stay cached ...
const SCRATCH_KEEP_MAX: usize = 3 << 20;
/// ... and from this many (32 MiB, the training process's mmap threshold: `src/memory.rs`) on.
/// Between the two, a freed buffer stays in the allocator's heap, which hands it out again
/// without page faults, while a cached one is pinned through the step's memory peak. Measured
/// (`lieposenet bench`, Xeon model 167): caching layer 4's 16.8 MB U at 128×171 held the peak
/// RSS 7–10 MB higher (794 against 784 MB on one thread), for a memset of each fresh buffer
/// (training within noise); at 256×341, whose layer-4 U (38 MB) is mapped afresh per call, not
/// caching raised the peak by 9–32 MB, and freeing its layer-3 U (9.4 MB: a lower bound of
/// 8 MiB) by 5 MB.
const MMAP_FLOATS: usize = 8 << 20;

/// A buffer of at least `n` floats, contents unspecified (stale or zero).
fn take_scratch(n: usize) -> Vec<f32> {
    let mut v = std::mem::take(&mut *SCRATCH.lock().unwrap_or_else(|e| e.into_inner()));
    if v.len() < n {
        v.resize(n, 0.0);
    }
    v
}

/// Frees the cached buffer (inference, which prepares its weights once, has no use for it;
/// the next training call allocates it again).
pub fn release_scratch() {
    drop(std::mem::take(
        &mut *SCRATCH.lock().unwrap_or_else(|e| e.into_inner()),
    ));
}

/// Returns a buffer to the cache, keeping the larger of it and what the cache holds (sizes
/// between [`SCRATCH_KEEP_MAX`] and [`MMAP_FLOATS`] are freed instead).
fn give_scratch(v: Vec<f32>) {
    if (SCRATCH_KEEP_MAX + 1..MMAP_FLOATS).contains(&v.len()) {
        return;
    }
    let mut g = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
    if v.len() > g.len() {
        *g = v;
    }
}

/// The output tiling of one convolution (forward geometry).
#[derive(Clone, Copy, Debug)]
struct Tiles {
    mh: usize,
    mw: usize,
    h: usize,
    w: usize,
    ph: usize,
    pw: usize,
    oh: usize,
    ow: usize,
    tw: usize,
    per_img: usize,
    count: usize,
}

impl Tiles {
    fn new(g: &Conv2dGeom, mh: usize, mw: usize) -> Tiles {
        let (oh, ow) = (g.out_h(), g.out_w());
        let (th, tw) = (oh.div_ceil(mh), ow.div_ceil(mw));
        Tiles {
            mh,
            mw,
            h: g.h,
            w: g.w,
            ph: g.ph,
            pw: g.pw,
            oh,
            ow,
            tw,
            per_img: th * tw,
            count: g.n * th * tw,
        }
    }

    /// Image and output origin of tile `t`.
    #[inline(always)]
    fn locate(&self, t: usize) -> (usize, usize, usize) {
        let (img, r) = (t / self.per_img, t % self.per_img);
        (img, (r / self.tw) * self.mh, (r % self.tw) * self.mw)
    }
}

/// Where one lane's input tile lies in its plane: top-left input coordinate (may be negative
/// in the padding) and whether the whole αh × αw window is inside the image.
#[derive(Clone, Copy, Default)]
struct Window {
    iy0: isize,
    ix0: isize,
    interior: bool,
}

impl Window {
    #[inline(always)]
    fn new(tl: &Tiles, ah: usize, aw: usize, oy0: usize, ox0: usize) -> Window {
        let iy0 = oy0 as isize - tl.ph as isize;
        let ix0 = ox0 as isize - tl.pw as isize;
        let interior =
            iy0 >= 0 && ix0 >= 0 && iy0 as usize + ah <= tl.h && ix0 as usize + aw <= tl.w;
        Window { iy0, ix0, interior }
    }

    /// Copies the αh × αw window of `plane` (row length `w`, `h` rows; zeros outside) into
    /// `patch[i * αw + j]`. Used for windows that touch the padding.
    #[allow(clippy::too_many_arguments)]
    fn fill_patch(
        &self,
        plane: &[f32],
        h: usize,
        w: usize,
        ah: usize,
        aw: usize,
        patch: &mut [f32; PATCH],
    ) {
        // Loops of fixed length over at most 6 floats: as slice fills and copies they became
        // calls into memset / memcpy, which cost more than the copies (3 % of a training
        // step at 128×171, where 39 % of layer1's tiles touch the border).
        for v in patch.iter_mut().take(AMAX * AMAX) {
            *v = 0.0;
        }
        // Columns j_lo..j_hi of the window are inside the image.
        let j_lo = (-self.ix0).max(0) as usize;
        let j_hi = (w as isize - self.ix0).clamp(0, aw as isize) as usize;
        if j_lo >= j_hi {
            return;
        }
        let (x0, n) = ((self.ix0 + j_lo as isize) as usize, j_hi - j_lo);
        for i in 0..ah {
            let iy = self.iy0 + i as isize;
            if iy >= 0 && (iy as usize) < h {
                let src = &plane[iy as usize * w + x0..][..n];
                let dst = &mut patch[i * aw + j_lo..][..n];
                for j in 0..AMAX {
                    if j < n {
                        dst[j] = src[j];
                    }
                }
            }
        }
    }
}

/// The input planes copied once into zero-padded planes, so that every tile's α × α window
/// (and the whole-row over-read of [`load_tiles`]) lies inside one buffer: no tile needs a
/// bounds check or a padded copy of its own. Padded plane `p` starts at `p · hp · wp`; input
/// pixel (iy, ix) sits at row `iy + ph`, column `ix + pw`.
struct Padded {
    data: Vec<f32>,
    hp: usize,
    wp: usize,
}

impl Padded {
    fn new(x: &[f32], planes: usize, tl: &Tiles, ah: usize, aw: usize) -> Padded {
        let th = tl.per_img / tl.tw.max(1);
        let hp = ((th.max(1) - 1) * tl.mh + ah).max(tl.ph + tl.h);
        let wp = ((tl.tw.max(1) - 1) * tl.mw + aw).max(tl.pw + tl.w);
        let pl = hp * wp;
        // Not cached between calls: a cached copy of layer 1's input would sit in memory
        // through the next forward pass and raise the step's peak.
        // Written once, in parallel, element by element: a zeroed allocation first was a
        // serial memset of the whole copy (13 MB on layer 1 at 128×171).
        let len = planes * pl + LANES;
        let mut data: Vec<f32> = Vec::with_capacity(len);
        let (h, w, ph, pw) = (tl.h, tl.w, tl.ph, tl.pw);
        let zero = |d: &mut [std::mem::MaybeUninit<f32>]| {
            d.iter_mut().for_each(|v| _ = v.write(0.0));
        };
        let spare = &mut data.spare_capacity_mut()[..len];
        let (body, tail) = spare.split_at_mut(planes * pl);
        body.par_chunks_mut(pl)
            .zip(x.par_chunks(h * w))
            .for_each(|(dst, src)| {
                zero(&mut dst[..ph * wp]);
                for (iy, srow) in src.chunks_exact(w).enumerate() {
                    let drow = &mut dst[(iy + ph) * wp..][..wp];
                    zero(&mut drow[..pw]);
                    for (d, &v) in drow[pw..pw + w].iter_mut().zip(srow) {
                        d.write(v);
                    }
                    zero(&mut drow[pw + w..]);
                }
                zero(&mut dst[(ph + h) * wp..]);
            });
        // The over-read past the last plane.
        zero(tail);
        // SAFETY: every element of the `len` floats was written above: each plane's top rows,
        // every row's left padding, pixels and right padding, the bottom rows, and the tail.
        unsafe { data.set_len(len) };
        Padded { data, hp, wp }
    }

    /// Offset of the window of the tile with output origin (oy0, ox0) in padded plane `plane`.
    #[inline(always)]
    fn window(&self, plane: usize, oy0: usize, ox0: usize) -> usize {
        plane * self.hp * self.wp + oy0 * self.wp + ox0
    }

    /// The αh-row window at `off` with its over-read: `(αh - 1) · wp + LANES` floats.
    #[inline(always)]
    fn rows(&self, off: usize, ah: usize) -> &[f32] {
        &self.data[off..off + (ah - 1) * self.wp + LANES]
    }
}

/// Floats of the zero tile that lanes past the last tile read: α rows of stride α, plus the
/// over-read of [`load_tiles`] past the last row.
const PATCH: usize = (AMAX - 1) * AMAX + LANES;

/// Loads the αh × αw tile of every lane: lane `l` reads `src[l][i * rs[l] + j]`. Each tile row
/// is read as [`LANES`] contiguous floats (whole-vector loads) and the 8 × 8 block of rows is
/// transposed in registers, instead of assembling every vector from scattered lanes.
///
/// # Safety
/// Every `src[l]` must hold at least `(αh - 1) · rs[l] + LANES` floats.
#[inline(always)]
unsafe fn load_tiles<const S: bool>(
    ah: usize,
    aw: usize,
    src: &[&[f32]; LANES],
    rs: &[usize; LANES],
) -> [[V; AMAX]; AMAX] {
    let mut d = [[Z; AMAX]; AMAX];
    for (i, di) in d.iter_mut().enumerate().take(ah) {
        let rows: [V; LANES] = std::array::from_fn(|l| {
            // SAFETY: i·rs[l] + LANES ≤ (αh - 1)·rs[l] + LANES floats are readable (contract).
            unsafe { (src[l].as_ptr().add(i * rs[l]) as *const V).read_unaligned() }
        });
        #[cfg(target_arch = "x86_64")]
        if S {
            // SAFETY: S is true only inside the AVX2 + FMA dispatch.
            let cols = unsafe { simd::transpose8(&rows) };
            di[..aw].copy_from_slice(&cols[..aw]);
            continue;
        }
        for (j, dij) in di.iter_mut().enumerate().take(aw) {
            *dij = std::array::from_fn(|l| rows[l][j]);
        }
    }
    d
}

/// The weight tensor as the convolution at hand sees it: `[c_out, c_in, 3, 3]` directly, or
/// (backward-data) the flipped, transposed kernel of a `[c_in, c_out, 3, 3]` tensor.
#[derive(Clone, Copy)]
struct Weights<'a> {
    w: &'a [f32],
    /// The second dimension of the stored tensor.
    stored_c_in: usize,
    flipped: bool,
    /// Per output channel factor (inference's folded batch-norm), applied to each tap before
    /// the transform: the same bits as transforming pre-scaled weights.
    scale: Option<&'a [f32]>,
}

/// Whether this CPU runs AVX2 + FMA code (every AVX-512 CPU does; checked anyway).
#[cfg(target_arch = "x86_64")]
fn has_avx2_fma() -> bool {
    is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
}

/// Unit tests switch the SIMD data movement off to compare it with the scalar code bit for
/// bit on the same microkernel.
#[cfg(test)]
static FORCE_SCALAR: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

#[inline(always)]
fn scalar_forced() -> bool {
    #[cfg(test)]
    {
        FORCE_SCALAR.load(std::sync::atomic::Ordering::Relaxed)
    }
    #[cfg(not(test))]
    {
        false
    }
}

/// Defines `$name::<K>(isa, args..)`, which runs the `#[inline(always)]` body `$body::<K>`
/// compiled for AVX2 + FMA on the AVX2 and AVX-512 paths, so the 8-lane loops of the transforms
/// become ymm code. (Compiled for AVX-512 instead, LLVM turns the F4 transposes into gathers and
/// scatters, which measured 1.5–2× slower.) The transforms use no FMA contraction, so every
/// variant gives the same bits.
macro_rules! isa_dispatch {
    ($name:ident => $body:ident ($($arg:ident : $ty:ty),* $(,)?)) => {
        #[allow(clippy::too_many_arguments)]
        fn $name<K: Shape>(isa: Isa, $($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn v256<K: Shape>($($arg: $ty),*) {
                    $body::<K, true>($($arg),*)
                }
                if matches!(isa, Isa::Avx512 | Isa::Avx2) && has_avx2_fma() && !scalar_forced() {
                    // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                    return unsafe { v256::<K>($($arg),*) };
                }
            }
            let _ = isa;
            $body::<K, false>($($arg),*)
        }
    };
}

/// Transforms every kernel into packed A panels, panel-major: panel `p` (rows `p·mr ..`) holds,
/// for each ξ, `c_in` steps of `mr` floats, at `((p · T + ξ) · c_in + ci) · mr + lane`. Rows past
/// `c_out` stay zero.
fn transform_weights<K: Shape>(micro: &Micro, c_out: usize, c_in: usize, wt: &Weights) -> Vec<f32> {
    // Padding rows (past c_out) may hold stale values from an earlier call: they only reach
    // GEMM output rows that the output transform never reads.
    let mut u = take_scratch(u_len::<K>(micro, c_out, c_in));
    transform_weights_into::<K>(micro, c_out, c_in, wt, &mut u);
    u
}

/// Floats of the transformed weights `U`.
fn u_len<K: Shape>(micro: &Micro, c_out: usize, c_in: usize) -> usize {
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

/// The transformed weights of [`forward_scaled`], to keep and reuse across calls with the same
/// weights and scale (inference): pass them to [`forward_prepared`].
pub fn prepare_forward_scaled(
    micro: &Micro,
    g: &Conv2dGeom,
    tile: Tile,
    w: &[f32],
    scale: &[f32],
) -> Vec<f32> {
    assert!(supports(g), "winograd: unsupported geometry {g:?}");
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
    let mut u = vec![0.0; by_tile!(tile, u_len(micro, g.c_out, g.c_in))];
    by_tile!(
        tile,
        transform_weights_into(micro, g.c_out, g.c_in, &wt, &mut u)
    );
    u
}

/// [`forward_scaled`] from weights transformed once by [`prepare_forward_scaled`] (same
/// microkernel, tile and weight shape): the same bits.
pub fn forward_prepared(
    micro: &Micro,
    g: &Conv2dGeom,
    tile: Tile,
    u: &[f32],
    x: &[f32],
    y: &mut [f32],
) {
    assert!(supports(g), "winograd: unsupported geometry {g:?}");
    let need = by_tile!(tile, u_len(micro, g.c_out, g.c_in));
    assert_eq!(u.len(), need, "winograd: prepared weights of another shape");
    assert_eq!(x.len(), g.x_len(), "winograd: x");
    assert_eq!(y.len(), g.y_len(), "winograd: y");
    if y.is_empty() {
        return;
    }
    by_tile!(tile, conv_core_u(micro, g, u, x, y))
}

isa_dispatch!(weight_panel => weight_panel_body(
    wt: &Weights, p: usize, mr: usize, c_out: usize, c_in: usize, up: &mut [f32],
));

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
    let aw = K::AW;
    for c0 in (0..mr).step_by(LANES) {
        let lanes = LANES.min(mr - c0).min(c_out.saturating_sub(p * mr + c0));
        if lanes == 0 {
            break;
        }
        let co0 = p * mr + c0;
        // Tap (co, ci, k) of the kernel as the convolution sees it sits at
        // co·s_co + ci·s_ci + k·s_k + off (a flipped kernel reads its taps backwards).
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
        #[cfg(target_arch = "x86_64")]
        if S {
            use core::arch::x86_64::*;
            // SAFETY (all intrinsics below): AVX2 + FMA (S).
            let (idx, mask, sc) = unsafe {
                let idx: [i32; LANES] =
                    std::array::from_fn(|l| ((co0 + l.min(lanes - 1)) * s_co) as i32);
                let m: [i32; LANES] = std::array::from_fn(|l| if l < lanes { -1 } else { 0 });
                (
                    _mm256_loadu_si256(idx.as_ptr() as *const __m256i),
                    _mm256_castsi256_ps(_mm256_loadu_si256(m.as_ptr() as *const __m256i)),
                    wt.scale.map(|_| _mm256_loadu_ps(scale.as_ptr())),
                )
            };
            assert!(
                (last as u64) < i32::MAX as u64,
                "winograd: weights too large to gather"
            );
            // 8 lanes inside one panel row (AVX-512's mr = 8) go straight to U; AVX2's
            // mr = 6 through a buffer, `lanes` floats per ξ.
            let direct = c0 + LANES <= mr;
            let mut buf = [0.0f32; AMAX * AMAX * LANES];
            for ci in 0..c_in {
                let off = ci * mr + c0;
                let (dst, stride) = match direct {
                    true => (up[off..].as_mut_ptr(), c_in * mr),
                    false => (buf.as_mut_ptr(), LANES),
                };
                assert!(!direct || off + (K::T - 1) * c_in * mr + LANES <= up.len());
                // SAFETY: AVX2 + FMA (S); every unmasked tap (co0 + l)·s_co + ci·s_ci + off0 +
                // k·s_k is ≤ `last` < len (checked above); the T stores of 8 floats at
                // `dst` + ξ·stride stay inside this panel (asserted) or `buf`.
                unsafe {
                    simd::weight_group::<K>(
                        wt.w.as_ptr().add(ci * s_ci + off0),
                        idx,
                        mask,
                        s_k,
                        sc,
                        dst,
                        stride,
                    )
                };
                if !direct {
                    for xi in 0..K::T {
                        let o = xi * c_in * mr + off;
                        up[o..o + lanes].copy_from_slice(&buf[xi * LANES..][..lanes]);
                    }
                }
            }
            continue;
        }
        for ci in 0..c_in {
            let mut g = [[Z; AMAX]; AMAX];
            for (ky, gy) in g.iter_mut().enumerate().take(3) {
                for (kx, gyx) in gy.iter_mut().enumerate().take(3) {
                    let k = (ky * 3 + kx) as isize;
                    let at = (ci * s_ci + off0) as isize + k * s_k;
                    let raw: V = std::array::from_fn(|l| {
                        if l < lanes {
                            // SAFETY: at + (co0 + l)·s_co ≤ `last` < len (checked above).
                            unsafe { *wt.w.get_unchecked(((co0 + l) * s_co) + at as usize) }
                        } else {
                            0.0
                        }
                    });
                    // Scaled before the transform: the bits of transforming scaled weights.
                    *gyx = match wt.scale {
                        Some(_) => std::array::from_fn(|l| raw[l] * scale[l]),
                        None => raw,
                    };
                }
            }
            let u2 = transform::weight_2d::<K>(g);
            for (i, ui) in u2.iter().enumerate().take(K::AH) {
                for (j, uij) in ui.iter().enumerate().take(aw) {
                    let off = ((i * aw + j) * c_in + ci) * mr + c0;
                    let dst = &mut up[off..off + lanes];
                    if lanes == LANES {
                        // SAFETY: `dst` is LANES floats long.
                        unsafe { (dst.as_mut_ptr() as *mut V).write_unaligned(*uij) };
                    } else {
                        for l in 0..LANES {
                            if l < lanes {
                                dst[l] = uij[l];
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The forward blocking: `nb` tiles per block (a multiple of `nr`), `cobp` c_out panels per task.
#[derive(Clone, Copy, Debug)]
struct FwdPlan {
    nb: usize,
    nblocks: usize,
    cobp: usize,
    ncob: usize,
}

impl FwdPlan {
    fn new(micro: &Micro, t: usize, count: usize, c_in: usize, c_out: usize) -> FwdPlan {
        FwdPlan::new_mn(micro.mr, micro.nr, t, count, c_in, c_out)
    }

    fn new_mn(mr: usize, nr: usize, t: usize, count: usize, c_in: usize, c_out: usize) -> FwdPlan {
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
fn conv_core<K: Shape>(micro: &Micro, g: &Conv2dGeom, wt: &Weights, x: &[f32], y: &mut [f32]) {
    let u = transform_weights::<K>(micro, g.c_out, g.c_in, wt);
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
        || (Vec::new(), Vec::new()),
        |(v, c): &mut (Vec<f32>, Vec<f32>), task| {
            let (blk, cb) = (task / plan.ncob, task % plan.ncob);
            let t0 = blk * plan.nb;
            let nt = plan.nb.min(tl.count - t0);
            let npan = nt.div_ceil(nr);
            let nbr = npan * nr;
            let p0 = cb * plan.cobp;
            let np = plan.cobp.min(co_panels - p0);
            let (vxs, cxs) = (npan * c_in * nr, np * mr * nbr);
            v.resize(t * vxs, 0.0);
            c.resize(t * cxs, 0.0);

            input_block::<K>(isa, &tl, c_in, x, t0, nt, nr, npan, vxs, v);

            for xi in 0..t {
                for jp in 0..npan {
                    for ip in 0..np {
                        // SAFETY: the A panel ((p0+ip)·T + ξ) of `u` holds c_in·mr floats, the
                        // B panel (ξ·npan + jp) of `v` c_in·nr floats, and the C tile (rows
                        // ip·mr.., columns jp·nr.. of the ξ-th np·mr × nbr block) lies in `c`:
                        // all by the sizes set above.
                        unsafe {
                            micro.tile(
                                c_in,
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

isa_dispatch!(input_block => input_block_body(
    tl: &Tiles, c_in: usize, x: &[f32], t0: usize, nt: usize, nr: usize, npan: usize,
    xi_stride: usize, v: &mut [f32],
));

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
                    let (img, oy0, ox0) = tl.locate(t0 + j0 + l);
                    let wn = Window::new(tl, ah, aw, oy0, ox0);
                    let start = ((img * c_in * plane) as isize) + wn.iy0 * w as isize + wn.ix0;
                    let cols: [i32; LANES] = std::array::from_fn(|j| {
                        let ix = wn.ix0 + j as isize;
                        if j < aw && ix >= 0 && ix < w as isize {
                            -1
                        } else {
                            0
                        }
                    });
                    for i in 0..ah {
                        let iy = wn.iy0 + i as isize;
                        gr.off[i][l] = start + (i * w) as isize;
                        if iy >= 0 && iy < h as isize {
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

isa_dispatch!(output_block => output_block_body(
    tl: &Tiles, c_out: usize, co0: usize, co1: usize, t0: usize, nt: usize, nbr: usize,
    xi_stride: usize, c: &[f32], y: SendPtr,
));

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

/// Backward-weight (see the module comment).
fn bw_core<K: Shape>(micro: &Micro, g: &Conv2dGeom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    let (mr, nr, t) = (micro.mr, micro.nr, K::T);
    let (c_in, c_out) = (g.c_in, g.c_out);
    let (ci_pan, co_pan) = (c_in.div_ceil(nr), c_out.div_ceil(mr));
    let (ci_r, co_r) = (ci_pan * nr, co_pan * mr);
    let tl = Tiles::new(g, K::MH, K::MW);
    let kt = (BW_CHUNK_BUDGET / (t * (ci_r + co_r))).clamp(BW_CHUNK_MIN, BW_CHUNK_MAX);
    let isa = micro.isa;
    let xp = Padded::new(x, g.n * c_in, &tl, K::AH, K::AW);
    if bw_private_pays(t, co_r * ci_r, tl.count) {
        return bw_private::<K>(micro, g, &tl, &xp, dy, dw);
    }

    if tl.count <= kt {
        return bw_one_chunk::<K>(micro, g, &tl, &xp, dy, dw);
    }

    // Chunk 0 overwrites dU (accumulate = false); padding rows and columns (stale from an
    // earlier call) are never read by the final transform.
    let mut du = take_scratch(t * co_r * ci_r);
    // Cleared by all workers: as a serial memset per call the 8 MB pair cost 5 % of layers
    // 3-4's backward-weight; cached between calls instead, it added 8-12 MB to a step's peak.
    let mut vp = crate::zeroed_par(t * ci_r * kt.min(tl.count));
    let mut mp = crate::zeroed_par(t * co_r * kt.min(tl.count));
    for (chunk, t0) in (0..tl.count).step_by(kt).enumerate() {
        let k = kt.min(tl.count - t0);
        bw_chunk_panels::<K>(
            isa, &tl, c_in, c_out, &xp, dy, t0, k, mr, nr, &mut vp, &mut mp,
        );
        du[..t * co_r * ci_r]
            .par_chunks_mut(co_r * ci_r)
            .enumerate()
            .for_each(|(xi, d)| {
                for ip in 0..co_pan {
                    for jp in 0..ci_pan {
                        // SAFETY: A panel (ξ·co_pan + ip) of `mp` holds k·mr floats, B panel
                        // (ξ·ci_pan + jp) of `vp` k·nr floats (the chunk layout written above),
                        // and the C tile at rows ip·mr, columns jp·nr of dU[ξ] (co_r × ci_r,
                        // row stride ci_r) lies inside `d`.
                        unsafe {
                            micro.tile(
                                k,
                                mp.as_ptr().add((xi * co_pan + ip) * k * mr),
                                vp.as_ptr().add((xi * ci_pan + jp) * k * nr),
                                d.as_mut_ptr().add(ip * mr * ci_r + jp * nr),
                                ci_r,
                                chunk > 0,
                            );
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

/// Writes the packed `V` and `dM` panels of tiles `t0 .. t0 + k` (chunk columns `0..k`, see
/// [`bw_tile_body`]) into `vp` and `mp`, tasks of [`BW_TILES_PER_TASK`] tiles.
#[allow(clippy::too_many_arguments)]
fn bw_chunk_panels<K: Shape>(
    isa: Isa,
    tl: &Tiles,
    c_in: usize,
    c_out: usize,
    xp: &Padded,
    dy: &[f32],
    t0: usize,
    k: usize,
    mr: usize,
    nr: usize,
    vp: &mut [f32],
    mp: &mut [f32],
) {
    let (vpp, mpp) = (SendPtr(vp.as_mut_ptr()), SendPtr(mp.as_mut_ptr()));
    (0..k.div_ceil(BW_TILES_PER_TASK))
        .into_par_iter()
        .for_each(|task| {
            let j1 = ((task + 1) * BW_TILES_PER_TASK).min(k);
            for j in task * BW_TILES_PER_TASK..j1 {
                bw_tile::<K>(isa, tl, c_in, c_out, xp, dy, t0, j, k, mr, nr, vpp, mpp);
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
fn bw_one_chunk<K: Shape>(
    micro: &Micro,
    g: &Conv2dGeom,
    tl: &Tiles,
    xp: &Padded,
    dy: &[f32],
    dw: &mut [f32],
) {
    let (mr, nr, t) = (micro.mr, micro.nr, K::T);
    let (c_in, c_out) = (g.c_in, g.c_out);
    let (ci_pan, co_pan) = (c_in.div_ceil(nr), c_out.div_ceil(mr));
    let (ci_r, co_r) = (ci_pan * nr, co_pan * mr);
    let isa = micro.isa;
    let k = tl.count;
    let mut vp = crate::zeroed_par(t * ci_r * k);
    let mut mp = crate::zeroed_par(t * co_r * k);
    bw_chunk_panels::<K>(isa, tl, c_in, c_out, xp, dy, 0, k, mr, nr, &mut vp, &mut mp);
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
            for xi in 0..t {
                for jp in 0..ci_pan {
                    // One B panel, in L1, against the group's A panels.
                    for ip in 0..np {
                        // SAFETY: A panel (ξ·co_pan + p0 + ip) of `mp` holds k·mr floats, B
                        // panel (ξ·ci_pan + jp) of `vp` k·nr floats (bw_tile's layout), and the
                        // C tile at rows ξ·gm + ip·mr.., columns jp·nr.. of the slab (row
                        // stride ci_r) lies in it.
                        unsafe {
                            micro.tile(
                                k,
                                mp.as_ptr().add((xi * co_pan + p0 + ip) * k * mr),
                                vp.as_ptr().add((xi * ci_pan + jp) * k * nr),
                                slab.as_mut_ptr().add((xi * gm + ip * mr) * ci_r + jp * nr),
                                ci_r,
                                false,
                            );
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
fn bw_private_pays(t: usize, cc: usize, tiles: usize) -> bool {
    t * cc <= BW_PRIVATE_DU && tiles >= BW_PRIVATE_TASKS * BW_SUB_TILES
}

/// Backward-weight for few channels and many tiles (layer 1): the shared-chunk scheme above
/// writes 2.25× the input and dy as transformed panels per call, which on layer 1 leave the
/// cache and come back for the GEMM (measured: two thirds of the call in the transforms).
/// Here each of [`BW_PRIVATE_TASKS`] fixed tile ranges transforms [`BW_SUB_TILES`] tiles at a
/// time into panels that stay in its core's L2 and multiplies them at once into its own dU;
/// the task dUs are then summed in task order. The partition depends on the geometry only, so
/// the bits do not depend on the thread count.
fn bw_private<K: Shape>(
    micro: &Micro,
    g: &Conv2dGeom,
    tl: &Tiles,
    xp: &Padded,
    dy: &[f32],
    dw: &mut [f32],
) {
    let (mr, nr, t) = (micro.mr, micro.nr, K::T);
    let (c_in, c_out) = (g.c_in, g.c_out);
    let (ci_pan, co_pan) = (c_in.div_ceil(nr), c_out.div_ceil(mr));
    let (ci_r, co_r) = (ci_pan * nr, co_pan * mr);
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
                        bw_tile::<K>(isa, tl, c_in, c_out, xp, dy, s0, j, k, mr, nr, vpp, mpp);
                    }
                    for xi in 0..t {
                        for jp in 0..ci_pan {
                            for ip in 0..co_pan {
                                // SAFETY: as in bw_core: A panel (ξ, ip) of `mp` holds k·mr
                                // floats, B panel (ξ, jp) of `vp` k·nr, and the C tile at rows
                                // ip·mr, columns jp·nr of this part's dU[ξ] lies in `dup`.
                                unsafe {
                                    micro.tile(
                                        k,
                                        mp.as_ptr().add((xi * co_pan + ip) * k * mr),
                                        vp.as_ptr().add((xi * ci_pan + jp) * k * nr),
                                        dup.as_mut_ptr()
                                            .add(xi * co_r * ci_r + ip * mr * ci_r + jp * nr),
                                        ci_r,
                                        si > 0,
                                    );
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
    tl: &Tiles, c_in: usize, c_out: usize, xp: &Padded, dy: &[f32], t0: usize, j: usize,
    k: usize, mr: usize, nr: usize, vp: SendPtr, mp: SendPtr,
));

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
    tl: &Tiles,
    c_in: usize,
    c_out: usize,
    xp: &Padded,
    dy: &[f32],
    t0: usize,
    j: usize,
    k: usize,
    mr: usize,
    nr: usize,
    vp: SendPtr,
    mp: SendPtr,
) {
    let (ah, aw, mh, mw) = (K::AH, K::AW, K::MH, K::MW);
    let (ci_pan, co_pan) = (c_in.div_ceil(nr), c_out.div_ceil(mr));
    let (img, oy0, ox0) = tl.locate(t0 + j);
    let pl = xp.hp * xp.wp;
    let base = xp.window(img * c_in, oy0, ox0);
    let zeros = [0.0f32; PATCH];
    #[cfg(target_arch = "x86_64")]
    let whole_in = if S {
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
        for c0 in (0..full).step_by(LANES) {
            let start = base + c0 * pl;
            // The last lane's window with its over-read, inside the padded copy.
            let _ = xp.rows(start + (LANES - 1) * pl, ah);
            debug_assert!(c0 % nr + LANES <= nr);
            let off = (c0 / nr * k + j) * nr + c0 % nr;
            // SAFETY: AVX2 + FMA (S); every lane's αh rows of 8 floats lie in the padded
            // copy (checked just above for the last lane, the others precede it); the T
            // vectors at `off` + ξ·xi_step are (ξ, panel, column j, lanes c0 % nr ..) of the
            // chunk's packed V inside `vp` (t · ci_r · k floats), which tile j owns.
            unsafe {
                simd::input_group::<K>(xp.data.as_ptr().add(start), &gr, vp.get().add(off), xi_step)
            };
        }
        full
    } else {
        0
    };
    #[cfg(not(target_arch = "x86_64"))]
    let whole_in = 0;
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
        let whole = lanes == LANES && (c0 % nr) + LANES <= nr;
        // Offsets of (ξ = 0, panel, column j, lane) per lane; ξ adds `xi_step`.
        let xi_step = ci_pan * k * nr;
        let lane_off: [usize; LANES] = std::array::from_fn(|l| {
            let ci = c0 + l.min(lanes - 1);
            (ci / nr * k + j) * nr + ci % nr
        });
        for (xi, dv) in d
            .iter()
            .take(ah)
            .flat_map(|r| r.iter().take(aw))
            .enumerate()
        {
            if whole {
                // SAFETY: the LANES floats at `lane_off[0]` + ξ·xi_step are (ξ, panel, column
                // j, lanes c0 % nr ..) of the chunk's packed V, inside `vp` (t · ci_r · k
                // floats); tile j belongs to this task alone.
                unsafe {
                    (vp.get().add(xi * xi_step + lane_off[0]) as *mut V).write_unaligned(*dv)
                };
            } else {
                for (l, &val) in dv.iter().enumerate().take(lanes) {
                    // SAFETY: as above, one lane.
                    unsafe { *vp.get().add(xi * xi_step + lane_off[l]) = val };
                }
            }
        }
    }
    let (oh, ow) = (tl.oh, tl.ow);
    let (rh, rw) = (mh.min(oh - oy0), mw.min(ow - ox0));
    #[cfg(target_arch = "x86_64")]
    let whole_out = if S && mw == 4 && mr.is_multiple_of(LANES) {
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
            let src: [*const f32; LANES] =
                std::array::from_fn(|l| dy[base + l * oh * ow..].as_ptr());
            let off = (o0 / mr * k + j) * mr + o0 % mr;
            // SAFETY: AVX2 + FMA (S); the unmasked rh × rw elements of each lane lie in dy
            // (checked above for the last lane); the T vectors at `off` + ξ·xi_step are
            // (ξ, panel, column j, lanes o0 % mr ..) of the chunk's packed dM inside `mp`
            // (mr is a multiple of 8, so the 8 lanes are in one panel), which tile j owns.
            unsafe { simd::adjoint_group4::<K>(&src, ow, &mask, mp.get().add(off), xi_step) };
        }
        full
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
        let whole = lanes == LANES && (o0 % mr) + LANES <= mr;
        // Lanes in the first panel when all 8 fit in it and the next one (else 0).
        let first = mr - o0 % mr;
        let split = if !whole && lanes == LANES && first < LANES && LANES - first <= mr {
            first
        } else {
            0
        };
        let xi_step = co_pan * k * mr;
        let lane_off: [usize; LANES] = std::array::from_fn(|l| {
            let co = o0 + l.min(lanes - 1);
            (co / mr * k + j) * mr + co % mr
        });
        for (xi, dv) in dm
            .iter()
            .take(ah)
            .flat_map(|r| r.iter().take(aw))
            .enumerate()
        {
            if whole {
                // SAFETY: the LANES floats at `lane_off[0]` + ξ·xi_step are (ξ, panel, column
                // j, lanes o0 % mr ..) of the chunk's packed dM, inside `mp` (t · co_r · k
                // floats); tile j belongs to this task alone.
                unsafe {
                    (mp.get().add(xi * xi_step + lane_off[0]) as *mut V).write_unaligned(*dv)
                };
            } else if split > 0 {
                // The 8 lanes straddle two panels (AVX2's mr = 6): two contiguous runs, each
                // one fixed-size move.
                // SAFETY: as above; lanes 0..split are contiguous from lane_off[0], lanes
                // split..8 from lane_off[split] (each inside one panel).
                unsafe {
                    store_run(mp.get().add(xi * xi_step + lane_off[0]), &dv[..split]);
                    store_run(mp.get().add(xi * xi_step + lane_off[split]), &dv[split..]);
                }
            } else {
                for (l, &val) in dv.iter().enumerate().take(lanes) {
                    // SAFETY: as above, one lane.
                    unsafe { *mp.get().add(xi * xi_step + lane_off[l]) = val };
                }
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

/// Cost-model constants in nanoseconds: least-squares fits (relative error weighting) to the
/// medians of `benches/winograd.rs` (`LIEPOSENET_WINOGRAD=off`, so its "direct" column is the
/// direct kernel) at 2 threads, batch 32, both inputs, two runs: 192 Winograd timings (4 tiles)
/// and 48 direct ones, on the 2-core Xeon with AVX-512 of 2026-12-17 (lscpu family 6 model
/// 167). With them [`choose`] picked the fastest measured method in 48 of 48 cases at 2 threads
/// and in 22 of 24 at 1 thread (the other two within 1.11× of the fastest). A per-image weight
/// term for the direct kernel (an earlier fit's) came out negative here and was dropped.
mod model {
    /// Winograd's ξ-wise GEMMs, per FLOP issued (tiles and channels padded to the tile shape).
    pub const WINO_NS_PER_FLOP: f64 = 0.00451;
    /// Data transforms (input, output or their adjoints), per transformed value.
    pub const NS_PER_TRANSFORMED: f64 = 0.420;
    /// Weight transform (or its adjoint), per transformed value.
    pub const NS_PER_WEIGHT_VALUE: f64 = 0.524;
    /// Direct forward / backward-data (implicit-GEMM), per FLOP.
    pub const DIRECT_NS_PER_FLOP: f64 = 0.00525;
    /// Direct backward-weight, per FLOP.
    pub const DIRECT_BW_NS_PER_FLOP: f64 = 0.00533;
}

/// Modelled time (ns) of one pass by Winograd with `tile`.
fn cost(g: &Conv2dGeom, pass: Pass, tile: Tile, mr: usize, nr: usize) -> f64 {
    let t = tile.points() as f64;
    // Backward-data is the forward conv from c_out to c_in producing the h × w plane.
    let (ci, co, oh, ow) = match pass {
        Pass::BackwardData => (g.c_out, g.c_in, g.h, g.w),
        _ => (g.c_in, g.c_out, g.out_h(), g.out_w()),
    };
    let tiles = g.n * tile.count(oh, ow);
    let up = |v: usize, q: usize| v.div_ceil(q) as f64 * q as f64;
    let gemm = match pass {
        // M = c_out (padded to mr), N = tiles (padded to nr), K = c_in.
        Pass::Forward | Pass::BackwardData | Pass::Inference => {
            2.0 * t * up(co, mr) * ci as f64 * up(tiles, nr)
        }
        // M = c_out, N = c_in (padded to nr), K = tiles.
        Pass::BackwardWeight => 2.0 * t * up(co, mr) * up(ci, nr) * tiles as f64,
    };
    // The forward's input transform runs once per c_out block.
    let ncob = match pass {
        Pass::Forward | Pass::BackwardData | Pass::Inference => {
            FwdPlan::new_mn(mr, nr, t as usize, tiles.max(1), ci, co).ncob
        }
        Pass::BackwardWeight => 1,
    };
    let data = t * tiles as f64 * (ci * ncob + co) as f64;
    let weights = match pass {
        Pass::Inference => 0.0,
        _ => t * (ci * co) as f64,
    };
    gemm * model::WINO_NS_PER_FLOP
        + data * model::NS_PER_TRANSFORMED
        + weights * model::NS_PER_WEIGHT_VALUE
}

/// Modelled time (ns) of the direct kernel.
fn direct_cost(g: &Conv2dGeom, pass: Pass) -> f64 {
    match pass {
        Pass::Forward | Pass::BackwardData | Pass::Inference => {
            g.flops() * model::DIRECT_NS_PER_FLOP
        }
        Pass::BackwardWeight => g.flops() * model::DIRECT_BW_NS_PER_FLOP,
    }
}

/// The tile for one pass of `g`, or `None` where the direct kernel is modelled cheaper (or
/// Winograd does not apply). The model ([`model`]) counts the ξ-wise GEMM FLOPs including the
/// padding of edge tiles past the plane and of channels and tiles to the microkernel's tile
/// shape, the data transforms per value (the forward's input transform once per c_out block)
/// and the weight transform per value, against the direct kernel's FLOPs. On ResNet34 at
/// batch 32 it picks F4 for layers 1–3 at 128×171 and layers 1–2 at 64×85; on 4×6 planes F2
/// for forward and backward-data and F4x3 for backward-weight (whose dU per tile point is
/// summed over fewer tiles); on layer 4's 2×3 plane at 64×85 direct for forward and
/// backward-data and F2x3 (the whole plane in one tile) for backward-weight; and direct for
/// layer 4 at batch 1 (the weight transform costs more than the convolution).
/// [`Pass::Inference`] (weights transformed once and kept) follows the forward where that
/// holds U within 2.5× the weights or is modelled clearly faster than the best tile that does;
/// where the forward is direct (layer 4 at 64×85) it models the bounded tiles without the weight
/// transform (F2x3 there, on the 8×32 kernel that suits its 32 tiles).
pub fn choose(g: &Conv2dGeom, pass: Pass) -> Option<Tile> {
    if !supports(g) || g.n == 0 || g.c_in == 0 || g.c_out == 0 {
        return None;
    }
    if pass == Pass::Inference {
        // Inference keeps every layer's transformed weights for the whole run, so it bounds
        // them: U at most 2.5× the weights (F(2×2) and F(2×3) hold 1.8× and 2.2×, F(4×3) 3.3×,
        // F(4×4) 4×). It runs the training forward's tile where that is within the bound,
        // holds at most 4 MiB (layers 1–2), or is modelled at least 1.4× faster than the best
        // tile within the bound (F4 on layer 3's 8×11 plane: 1.5–1.8×); otherwise the best
        // bounded tile (AVX2's F4x3 on layer 3's 4×6 plane at 64×85, modelled 1.33× F2x3's
        // speed and measured no faster, held 3.3× the weights: +29 MB over F2x3). Where the
        // forward is direct (the weight transform per call is what made Winograd lose: layer 4
        // at 64×85 on AVX-512), it takes the bounded tile that pays once the weights are
        // transformed once.
        let bounded = |t: Tile| 2 * t.points() <= 5 * 9;
        let micro = Micro::active();
        // `conv_core_u` runs the kernel the tile count suits.
        let inference_cost = |t: Tile| {
            let m = micro.for_columns(g.n * t.count(g.out_h(), g.out_w()));
            cost(g, pass, t, m.mr, m.nr)
        };
        let direct = direct_cost(g, pass);
        let best_bounded = Tile::ALL
            .into_iter()
            .filter(|&t| bounded(t))
            .map(|t| (t, inference_cost(t)))
            .filter(|&(_, c)| c < direct)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        return match (choose(g, Pass::Forward), best_bounded) {
            (Some(t), Some((b, cb)))
                if !bounded(t)
                    && t.points() * g.c_in * g.c_out * 4 > 4 << 20
                    && inference_cost(t) * 1.4 > cb =>
            {
                Some(b)
            }
            (Some(t), _) => Some(t),
            (None, b) => b.map(|(t, _)| t),
        };
    }
    // Backward-weight's columns are c_in: it runs the kernel `for_columns` picks for them.
    let micro = match pass {
        Pass::BackwardWeight => Micro::active().for_columns(g.c_in),
        _ => Micro::active(),
    };
    let direct = direct_cost(g, pass);
    Tile::ALL
        .into_iter()
        .map(|t| (t, cost(g, pass, t, micro.mr, micro.nr)))
        .filter(|&(_, c)| c < direct)
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|(t, _)| t)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fill(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s >> 8) as f32 / (1u32 << 24) as f32 - 0.5
            })
            .collect()
    }

    /// The register transposes (tile loads, output stores, dy loads) give exactly the bits
    /// of the scalar data movement, on every 3-kernel pass, both tiles, full and partial edge
    /// tiles and channel counts that are not multiples of 8. (The only test in this binary
    /// that runs Winograd, so the switch cannot leak into another test.)
    #[test]
    fn backward_weight_private_path_matches_naive_for_any_thread_count() {
        // Many tiles, few channels: layer 1's path. Both tiles, every microkernel.
        let g = Conv2dGeom {
            n: 4,
            c_in: 16,
            h: 32,
            w: 34,
            c_out: 24,
            kh: 3,
            kw: 3,
            sh: 1,
            sw: 1,
            ph: 1,
            pw: 1,
        };
        let (x, dy) = (fill(g.x_len(), 5), fill(g.y_len(), 6));
        let mut want = vec![0.0; g.w_len()];
        crate::naive::conv2d_backward_weight(&g, &x, &dy, &mut want);
        let mag = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        for micro in Micro::all() {
            let isa = (micro.isa, micro.mr, micro.nr);
            for tile in Tile::ALL {
                let (co_r, ci_r) = (
                    g.c_out.div_ceil(micro.mr) * micro.mr,
                    g.c_in.div_ceil(micro.nr) * micro.nr,
                );
                let tiles = g.n * tile.count(g.out_h(), g.out_w());
                assert!(
                    bw_private_pays(tile.points(), co_r * ci_r, tiles),
                    "{isa:?} {tile:?}"
                );
                let run = |threads: usize| {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    let mut dw = vec![0.0; g.w_len()];
                    pool.install(|| backward_weight_with(micro, &g, tile, &x, &dy, &mut dw));
                    dw
                };
                let one = run(1);
                for (i, (&got, &w)) in one.iter().zip(&want).enumerate() {
                    assert!(
                        (got - w).abs() <= 1e-4 * mag,
                        "{isa:?} {tile:?} dw[{i}]: {got} vs {w}"
                    );
                }
                for threads in [2, 3] {
                    let other = run(threads);
                    assert!(
                        one.iter()
                            .zip(&other)
                            .all(|(p, q)| p.to_bits() == q.to_bits()),
                        "{isa:?} {tile:?}: 1 vs {threads} threads"
                    );
                }
            }
        }
    }

    #[test]
    fn simd_data_movement_equals_scalar() {
        use std::sync::atomic::Ordering;
        for isa in crate::micro::available() {
            if !matches!(isa, Isa::Avx2 | Isa::Avx512) {
                continue;
            }
            let micro = Micro::for_isa(isa);
            for (n, c_in, h, w, c_out, p) in [
                (2, 16, 12, 17, 24, 1),
                (3, 5, 9, 7, 11, 1),
                (1, 9, 8, 8, 8, 0),
                (2, 8, 6, 13, 16, 2),
            ] {
                let g = Conv2dGeom {
                    n,
                    c_in,
                    h,
                    w,
                    c_out,
                    kh: 3,
                    kw: 3,
                    sh: 1,
                    sw: 1,
                    ph: p,
                    pw: p,
                };
                let (x, wt, dy) = (fill(g.x_len(), 1), fill(g.w_len(), 2), fill(g.y_len(), 3));
                for tile in Tile::ALL {
                    let run = || {
                        let mut y = vec![0.0; g.y_len()];
                        let mut dx = vec![0.0; g.x_len()];
                        let mut dw = vec![0.0; g.w_len()];
                        forward_with(micro, &g, tile, &x, &wt, &mut y);
                        backward_data_with(micro, &g, tile, &dy, &wt, &mut dx);
                        backward_weight_with(micro, &g, tile, &x, &dy, &mut dw);
                        [y, dx, dw].map(|v| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>())
                    };
                    FORCE_SCALAR.store(true, Ordering::Relaxed);
                    let scalar = run();
                    FORCE_SCALAR.store(false, Ordering::Relaxed);
                    let simd = run();
                    assert!(scalar == simd, "{isa:?} {tile:?} {g:?}");
                }
            }
        }
    }
}
