//! Convolution as GEMM on the active microkernel, with no materialised im2col for forward.
//!
//! The GEMM's N dimension is the output pixels of all images in order (`j = img * P + pixel`),
//! cut into blocks that may span several images, so layers with tiny planes (layer4 at 2×3
//! pixels) still get GEMMs of a useful width.
//! - forward: `y = W · col(x)`. W is packed into A panels once per call and shared read-only
//!   by all tasks; each task packs the B panels of its pixel block straight from the images
//!   (implicit im2col) and writes its own columns of `y`.
//! - backward-data: `dcol = Wᵀ · dy` per pixel chunk (Wᵀ packed once, dy packed by contiguous
//!   copies), then col2im adds it into `dx`. Tasks own whole images of `dx`, so no two tasks
//!   ever add into the same pixel.
//! - backward-weight: `dW = dy · col(x)ᵀ`, K = all pixels of all images. Tasks own disjoint
//!   blocks of dW (column blocks, then output-channel blocks) and sum over the pixels in one
//!   fixed chunk order.
//!
//! Determinism: every microkernel sums each output element over K in order, starting from the
//! previous value when accumulating (see [`crate::micro`]), so no blocking or task split
//! changes a bit, and no element is ever summed by two tasks. Results are bit-identical for any
//! thread count (on one ISA path: the paths' roundings differ).

mod implicit;
mod implicit_bw;
pub use implicit_bw::{backward_weight_implicit_applies, conv2d_backward_weight_implicit};
mod pack;
mod pack_pairs;
pub mod taps;
mod transposed;

use crate::bf16::pairs::{to_pairs, Operand};
use crate::geom::Conv2dGeom;
use crate::micro::Micro;
use crate::par::SendPtr;
use pack::{
    col2im_add, col2im_add_raw, image_runs, pack_channels, pack_channels_t, pack_cols_t, segments,
};
use pack_pairs::{pack_b, pack_weight_pairs, Bf16Input};
use rayon::prelude::*;

/// Knobs of the work split. [`Tuning::default`] is what the public kernels use; tests shrink it
/// to force many blocks, chunks and task splits on small shapes. Every setting gives the same
/// bits (the split never changes any element's order of summation).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tuning {
    /// Forward / backward-data: largest packed B block (or column chunk) of one task, in floats
    /// (so it stays in L2) ...
    pub col_budget: usize,
    /// ... unless that leaves fewer pixel columns than this: with a deep K (layer4) a narrow
    /// block would stream all the packed weights from memory for a few columns. Backward-data
    /// also groups images until a task has this many columns.
    pub min_tile_pixels: usize,
    /// Forward / backward-data aim for at least this many tasks.
    pub min_tasks: usize,
    /// Backward-weight: smallest block of dW columns (column-matrix rows) per task ...
    pub kb_min: usize,
    /// ... at most this many such blocks ...
    pub kb_max_blocks: usize,
    /// ... and output-channel blocks are added until there are this many tasks.
    pub bw_target_tasks: usize,
    /// Backward-weight: pixels per K chunk (packed together, then one GEMM).
    pub bw_chunk: usize,
    /// Forward / backward-data: packed weights (floats) above which tasks split the weights'
    /// rows instead of the pixels. Splitting pixels makes every task stream all the weights,
    /// which on deep layers with small planes (layer4: 9.4 MB of weights for 192 columns)
    /// costs more than the arithmetic; split by rows, the pixels' packed B is made once and
    /// every weight is read once per super-block.
    pub a_split: usize,
    /// ... and the packed B of one super-block (floats) stays within this.
    pub super_budget: usize,
    /// Backward-weight: dW of at most this many floats (c_out · c_in · kh · kw) is summed by
    /// [`Tuning::bw_ranges`] fixed pixel ranges into one small dW each (0: never) ...
    pub bw_private: usize,
    /// ... this many ranges, summed in range order at the end.
    pub bw_ranges: usize,
    /// Forward by one GEMM per kernel tap over the pixels it reads inside the image
    /// ([`taps`]): `None` decides by the geometry ([`taps::pays`]), `Some` forces it.
    pub taps: Option<bool>,
}

impl Default for Tuning {
    fn default() -> Self {
        Tuning {
            col_budget: 1 << 18, // 1 MiB: a packed B block stays in a core's L2
            min_tile_pixels: 192,
            min_tasks: 4,
            kb_min: 96,
            kb_max_blocks: 6,
            bw_target_tasks: 4,
            bw_chunk: 384,
            a_split: 1 << 18,      // 1 MiB
            super_budget: 1 << 20, // 4 MiB
            bw_private: 96 << 10,  // 384 KiB: the stem, layer 2-3 downsamples, layer 2 3×3/2
            bw_ranges: 8,
            taps: None,
        }
    }
}

/// Rounds a block length down to a multiple of the kernel width `nr` when it spans at least
/// one; shorter blocks stay as they are (only tests ask for them).
fn round_block(len: usize, nr: usize) -> usize {
    let len = len.max(1);
    if len >= nr {
        len / nr * nr
    } else {
        len
    }
}

/// Packs the `m × k` matrix (element (i, p) at `a[i * rs + p * cs]`) into A panels, one rayon
/// task per panel.
fn pack_a_par(mk: &Micro, m: usize, k: usize, a: &[f32], rs: usize, cs: usize) -> Vec<f32> {
    let len = mk.packed_a_len(m, k);
    if m == 0 || k == 0 {
        return vec![0.0; len];
    }
    assert!(
        a.len() > (m - 1) * rs + (k - 1) * cs,
        "pack: source too short"
    );
    // Every float of every panel is written below (padding lanes as zeros), so the buffer
    // starts uninitialised and takes its length once packed: a memset of the whole packed
    // weights (9 MB on layer4) per call costs about as much as a third of the packing.
    let mut out: Vec<f32> = Vec::with_capacity(len);
    let op = SendPtr(out.as_mut_ptr());
    let mr = mk.mr;
    (0..m.div_ceil(mr)).into_par_iter().for_each(|q| {
        let rows = mr.min(m - q * mr);
        // SAFETY: rows q·mr.. of A lie inside `a` (checked above); panel q's k·mr floats lie
        // inside the buffer's capacity and belong to this task alone.
        unsafe {
            let (src, dst) = (a.as_ptr().add(q * mr * rs), op.get().add(q * k * mr));
            if cs == 1 {
                mk.pack_t(src, rs, rows, k, dst, mr);
            } else {
                crate::micro::pack_panels_raw(mr, rows, k, src, rs as isize, cs as isize, 1.0, dst);
            }
        }
    });
    // SAFETY: all `len` floats were written above.
    unsafe { out.set_len(len) };
    out
}

/// `y = conv(x, w)`; `y` is overwritten.
pub fn conv2d_forward(g: &Conv2dGeom, x: &[f32], w: &[f32], y: &mut [f32]) {
    conv2d_forward_tuned(g, &Tuning::default(), x, w, y)
}

/// [`conv2d_forward`] with output channel `co`'s kernel scaled by `scale[co]`: the same bits
/// as [`conv2d_forward`] on `w[co, ..] * scale[co]` (the scale is applied while packing).
pub fn conv2d_forward_scaled(g: &Conv2dGeom, x: &[f32], w: &[f32], scale: &[f32], y: &mut [f32]) {
    assert_eq!(scale.len(), g.c_out, "conv2d: one scale per output channel");
    forward_impl(Micro::active(), g, &Tuning::default(), x, w, Some(scale), y)
}

/// [`conv2d_forward`] under an explicit work split.
pub fn conv2d_forward_tuned(g: &Conv2dGeom, t: &Tuning, x: &[f32], w: &[f32], y: &mut [f32]) {
    forward_impl(Micro::active(), g, t, x, w, None, y)
}

/// [`conv2d_forward_tuned`] on a given microkernel: a bf16 pair kernel ([`Micro::pairs`])
/// gives the bf16 convolution (inputs rounded to bf16, f32 sums). Pair kernels never take
/// the taps path.
pub fn conv2d_forward_on(
    mk: &Micro,
    g: &Conv2dGeom,
    t: &Tuning,
    x: &[f32],
    w: &[f32],
    scale: Option<&[f32]>,
    y: &mut [f32],
) {
    forward_impl(mk, g, t, x, w, scale, y)
}

/// Whether a forward or backward-data on `mk` runs by taps.
fn by_taps(mk: &Micro, t: &Tuning, g: &Conv2dGeom) -> bool {
    !mk.pairs && t.taps.unwrap_or_else(|| taps::pays(g))
}

fn forward_impl(
    mk: &Micro,
    g: &Conv2dGeom,
    t: &Tuning,
    x: &[f32],
    w: &[f32],
    scale: Option<&[f32]>,
    y: &mut [f32],
) {
    g.check_lens(x.len(), w.len(), y.len(), ["x", "w", "y"]);
    if y.is_empty() {
        return;
    }
    if by_taps(mk, t, g) {
        return taps::ByTaps::new(g, mk, t.min_tasks).forward(x, w, scale, y);
    }
    if implicit::applies(g, mk) {
        let pa = implicit::pack_weights(mk, g, w, scale);
        return implicit::forward(mk, g, &pa, x, y);
    }
    let pa = pack_weights(g, mk, w, scale);
    forward_packed(g, t, mk, x, &pa, y);
}

/// The forward's packed (and scaled) weights on the im2col path.
fn pack_weights(g: &Conv2dGeom, mk: &Micro, w: &[f32], scale: Option<&[f32]>) -> Vec<f32> {
    let kk = g.c_in * g.kh * g.kw;
    if mk.pairs {
        return pack_weight_pairs(mk, g.c_out, kk, w, scale);
    }
    let mut pa = pack_a_par(mk, g.c_out, kk, w, kk, 1);
    if let Some(s) = scale {
        // Row i of A is output channel i: scale it in the packed panels (lane i % mr of
        // panel i / mr); padding rows stay zero.
        let panel = kk * mk.mr;
        if panel > 0 {
            pa.par_chunks_mut(panel).enumerate().for_each(|(q, dst)| {
                for step in dst.chunks_exact_mut(mk.mr) {
                    for (i, v) in step.iter_mut().enumerate() {
                        if let Some(&f) = s.get(q * mk.mr + i) {
                            *v *= f;
                        }
                    }
                }
            });
        }
    }
    to_pairs(mk, &mut pa, kk, Operand::A);
    pa
}

/// Whether the default forward of `g` runs by taps (else im2col).
pub(crate) fn forward_by_taps(g: &Conv2dGeom) -> bool {
    Tuning::default().taps.unwrap_or_else(|| taps::pays(g))
}

/// Weights packed once for [`forward_prepared`] (inference reuses them across calls): by taps
/// or for im2col, as the default forward of `g` runs.
pub fn prepare_forward_scaled(g: &Conv2dGeom, w: &[f32], scale: &[f32]) -> Vec<f32> {
    prepare_forward_scaled_on(Micro::active(), g, w, scale)
}

/// [`prepare_forward_scaled`] for a given microkernel (a pair kernel packs bf16 pairs).
pub fn prepare_forward_scaled_on(mk: &Micro, g: &Conv2dGeom, w: &[f32], scale: &[f32]) -> Vec<f32> {
    assert_eq!(w.len(), g.w_len(), "conv: w");
    assert_eq!(scale.len(), g.c_out, "conv: one scale per output channel");
    if !mk.pairs && forward_by_taps(g) {
        taps::pack_weights(g, mk, w, Some(scale))
    } else if implicit::applies(g, mk) {
        implicit::pack_weights(mk, g, w, Some(scale))
    } else {
        pack_weights(g, mk, w, Some(scale))
    }
}

/// [`conv2d_forward_scaled`] on weights from [`prepare_forward_scaled`]: the same bits.
pub fn forward_prepared(g: &Conv2dGeom, pa: &[f32], x: &[f32], y: &mut [f32]) {
    forward_prepared_on(Micro::active(), g, pa, x, y)
}

/// [`forward_prepared`] on weights from [`prepare_forward_scaled_on`] with the same kernel.
pub fn forward_prepared_on(mk: &Micro, g: &Conv2dGeom, pa: &[f32], x: &[f32], y: &mut [f32]) {
    assert_eq!(x.len(), g.x_len(), "conv: x");
    assert_eq!(y.len(), g.y_len(), "conv: y");
    if y.is_empty() {
        return;
    }
    let t = Tuning::default();
    if !mk.pairs && forward_by_taps(g) {
        taps::ByTaps::new(g, mk, t.min_tasks).forward_packed(x, pa, y)
    } else if implicit::applies(g, mk) {
        implicit::forward(mk, g, pa, x, y)
    } else {
        let kk = g.c_in * g.kh * g.kw;
        assert_eq!(
            pa.len(),
            mk.packed_a_len(g.c_out, kk),
            "conv: packed weights of another shape"
        );
        forward_packed(g, &t, mk, x, pa, y)
    }
}

/// The im2col forward on packed weights.
fn forward_packed(g: &Conv2dGeom, t: &Tuning, mk: &Micro, x: &[f32], pa: &[f32], y: &mut [f32]) {
    let p = g.out_h() * g.out_w();
    let kk = g.c_in * g.kh * g.kw;
    let nt = g.n * p;
    if pa.len() > t.a_split && g.c_out > mk.mr {
        return forward_row_split(g, t, mk, x, pa, SendPtr(y.as_mut_ptr()));
    }
    let want = nt.div_ceil(t.min_tasks.max(1));
    let nb = round_block(
        want.min(t.col_budget / kk.max(1))
            .max(t.min_tile_pixels.min(want)),
        mk.nr,
    );
    let yp = SendPtr(y.as_mut_ptr());
    let xb = mk.pairs.then(|| Bf16Input::new(g, mk, x));
    (0..nt.div_ceil(nb)).into_par_iter().for_each_init(
        || (Vec::new(), Vec::new(), Vec::new()),
        |(pb, cbuf, segs): &mut (Vec<f32>, Vec<f32>, _), bi| {
            let (j0, j1) = (bi * nb, ((bi + 1) * nb).min(nt));
            let cols = j1 - j0;
            pb.resize(mk.packed_b_len(kk, cols), 0.0);
            pack_b(g, mk, x, xb.as_ref(), (j0, j1), segs, pb);
            let (img, q0) = (j0 / p, j0 % p);
            if (j1 - 1) / p == img {
                // Inside one image: write y's rows directly (row stride P).
                // SAFETY: pa, pb hold the packed operands; C is rows 0..c_out, pixels
                // q0..q0+cols of image `img`: inside y, and only this block owns them.
                unsafe {
                    mk.gemm_packed_raw(
                        g.c_out,
                        cols,
                        kk,
                        pa.as_ptr(),
                        pb.as_ptr(),
                        yp.get().add(img * g.c_out * p + q0),
                        p,
                        false,
                    );
                }
                return;
            }
            cbuf.resize(g.c_out * cols, 0.0);
            mk.gemm_packed(g.c_out, cols, kk, pa, pb, cbuf, cols, false);
            for (img, q0, len, col) in image_runs(p, j0, j1) {
                for co in 0..g.c_out {
                    let src = &cbuf[co * cols + col - j0..][..len];
                    // SAFETY: pixels q0..q0+len of plane (img, co) are inside y and belong to
                    // this block's columns only.
                    unsafe {
                        std::ptr::copy_nonoverlapping(
                            src.as_ptr(),
                            yp.get().add((img * g.c_out + co) * p + q0),
                            len,
                        );
                    }
                }
            }
        },
    );
}

/// `dx = conv_backward_data(dy, w)` (the adjoint of [`conv2d_forward`] in `x`); overwritten.
pub fn conv2d_backward_data(g: &Conv2dGeom, dy: &[f32], w: &[f32], dx: &mut [f32]) {
    conv2d_backward_data_tuned(g, &Tuning::default(), dy, w, dx)
}

/// [`conv2d_backward_data`] under an explicit work split.
pub fn conv2d_backward_data_tuned(
    g: &Conv2dGeom,
    t: &Tuning,
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
) {
    conv2d_backward_data_on(Micro::active(), g, t, dy, w, dx)
}

/// Whether a bf16 forward of `g` runs as an implicit GEMM (by columns or by pixels:
/// `implicit`).
pub fn runs_implicit(g: &Conv2dGeom) -> bool {
    implicit::route(g).is_some()
}

/// The multiplies a bf16 forward of `g` does over the nominal ones: above 1 where it runs as
/// an implicit GEMM over virtual columns, which computes and drops the columns of the
/// padding, below 1 by pixels where the border rows' tiles skip the kernel rows that read
/// padding (`implicit`).
pub fn implicit_overhead(g: &Conv2dGeom) -> f64 {
    match implicit::route(g) {
        Some(implicit::Route::Columns) => {
            implicit::virtual_columns(g) as f64 / (g.out_h() * g.out_w()) as f64
        }
        Some(implicit::Route::Pixels) => implicit::pixels_work(g),
        None => 1.0,
    }
}

/// The forward geometry a pair kernel runs `g`'s backward-data as, where it does (stride 1;
/// see [`conv2d_backward_data_on`]).
pub fn backward_data_as_forward(g: &Conv2dGeom) -> Option<Conv2dGeom> {
    transposed::applies(g).then(|| transposed::transposed(g))
}

/// [`conv2d_backward_data_tuned`] on a given microkernel (see [`conv2d_forward_on`]). On a
/// pair kernel a stride-1 layer runs as the forward convolution of `dy` with the flipped,
/// transposed kernel (`transposed`).
pub fn conv2d_backward_data_on(
    mk: &Micro,
    g: &Conv2dGeom,
    t: &Tuning,
    dy: &[f32],
    w: &[f32],
    dx: &mut [f32],
) {
    g.check_lens(dx.len(), w.len(), dy.len(), ["dx", "w", "dy"]);
    if dx.is_empty() {
        return;
    }
    if mk.pairs && transposed::applies(g) {
        // The forward's bf16 pair packing, and no col2im (see `transposed`).
        let gt = transposed::transposed(g);
        if implicit::applies(&gt, mk) {
            return implicit::forward(mk, &gt, &implicit::pack_flipped(mk, g, w), dy, dx);
        }
        let pa = transposed::flipped_weight_pairs(mk, g, w);
        return forward_packed(&gt, t, mk, dy, &pa, dx);
    }
    let p = g.out_h() * g.out_w();
    let kk = g.c_in * g.kh * g.kw;
    if by_taps(mk, t, g) {
        return taps::ByTaps::new(g, mk, t.min_tasks).backward_data(dy, w, dx);
    }
    let x_plane = g.c_in * g.h * g.w;
    // Wᵀ: kk × c_out, element (r, co) at w[co * kk + r].
    let mut pa = pack_a_par(mk, kk, g.c_out, w, 1, kk);
    to_pairs(mk, &mut pa, g.c_out, Operand::A);
    if pa.len() > t.a_split && kk > mk.mr {
        return backward_data_row_split(g, t, mk, dy, &pa, dx);
    }
    // Whole images per task (so tasks never add into the same pixel), grouped when planes
    // are small; the chunk of columns per GEMM stays inside the budget.
    let imgs = t
        .min_tile_pixels
        .div_ceil(p)
        .min(g.n.div_ceil(t.min_tasks.max(1)))
        .max(1);
    let chunk = round_block(
        (t.col_budget / kk).max(t.min_tile_pixels.min(imgs * p)),
        mk.nr,
    );
    dx.par_chunks_mut(imgs * x_plane).enumerate().for_each_init(
        || (Vec::new(), Vec::new(), Vec::new()),
        |(pb, dcol, segs): &mut (Vec<f32>, Vec<f32>, _), (ti, dxg)| {
            dxg.fill(0.0);
            let img0 = ti * imgs;
            let (ja, jb) = (img0 * p, (img0 + dxg.len() / x_plane) * p);
            for j0 in (ja..jb).step_by(chunk) {
                let j1 = (j0 + chunk).min(jb);
                let cols = j1 - j0;
                pb.resize(mk.packed_b_len(g.c_out, cols), 0.0);
                pack_channels(mk.nr, g.c_out, p, dy, (j0, j1), pb);
                to_pairs(mk, pb, g.c_out, Operand::B);
                dcol.resize(kk * cols, 0.0);
                mk.gemm_packed(kk, cols, g.c_out, &pa, pb, dcol, cols, false);
                col2im_add(g, dcol, (j0, j1), segs, dxg, img0);
            }
        },
    );
}

/// Columns per super-block: whole panels, `k` packed steps each within the budget.
fn super_cols(t: &Tuning, mk: &Micro, k: usize, nt: usize) -> usize {
    round_block((t.super_budget / k.max(1)).max(mk.nr).min(nt), mk.nr)
}

/// Forward with tasks over blocks of output channels (see [`Tuning::a_split`]): per
/// super-block of columns, its B panels are packed in parallel, then each task multiplies its
/// rows of the packed weights `pa` against all of them. Same bits as the pixel split.
fn forward_row_split(g: &Conv2dGeom, t: &Tuning, mk: &Micro, x: &[f32], pa: &[f32], yp: SendPtr) {
    let p = g.out_h() * g.out_w();
    let kk = g.c_in * g.kh * g.kw;
    let nt = g.n * p;
    let nbs = super_cols(t, mk, kk, nt);
    let co_panels = g.c_out.div_ceil(mk.mr);
    let mbp = co_panels.div_ceil(t.min_tasks.max(1)).max(1);
    let mut pb = Vec::new();
    let xb = mk.pairs.then(|| Bf16Input::new(g, mk, x));
    for s0 in (0..nt).step_by(nbs) {
        let s1 = (s0 + nbs).min(nt);
        let cols = s1 - s0;
        pb.resize(mk.packed_b_len(kk, cols), 0.0);
        pb.par_chunks_mut(kk * mk.nr)
            .enumerate()
            .for_each_init(Vec::new, |segs, (q, dst)| {
                let c0 = s0 + q * mk.nr;
                let cols = (c0, (c0 + mk.nr).min(s1));
                pack_b(g, mk, x, xb.as_ref(), cols, segs, dst);
            });
        let (img, q0) = (s0 / p, s0 % p);
        let one_image = (s1 - 1) / p == img;
        let pb = &pb;
        (0..co_panels.div_ceil(mbp)).into_par_iter().for_each_init(
            Vec::new,
            |cbuf: &mut Vec<f32>, mb| {
                let i0 = mb * mbp * mk.mr;
                let rows = (mbp * mk.mr).min(g.c_out - i0);
                // Panel i0 / mr of the packed weights starts at i0 · kk.
                let a = &pa[i0 * kk..];
                if one_image {
                    // SAFETY: a, pb hold the packed operands of rows i0.., all columns; C is
                    // rows i0..i0+rows, pixels q0..q0+cols of image `img`: inside y, and
                    // only this task writes them.
                    unsafe {
                        mk.gemm_packed_raw(
                            rows,
                            cols,
                            kk,
                            a.as_ptr(),
                            pb.as_ptr(),
                            yp.get().add((img * g.c_out + i0) * p + q0),
                            p,
                            false,
                        );
                    }
                    return;
                }
                cbuf.resize(rows * cols, 0.0);
                mk.gemm_packed(rows, cols, kk, a, pb, cbuf, cols, false);
                for (img, q0, len, col) in image_runs(p, s0, s1) {
                    for r in 0..rows {
                        let src = &cbuf[r * cols + col - s0..][..len];
                        // SAFETY: pixels q0..q0+len of plane (img, i0 + r) are inside y and
                        // belong to this task's rows only.
                        unsafe {
                            std::ptr::copy_nonoverlapping(
                                src.as_ptr(),
                                yp.get().add((img * g.c_out + i0 + r) * p + q0),
                                len,
                            );
                        }
                    }
                }
            },
        );
    }
}

fn gcd(a: usize, b: usize) -> usize {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// Backward-data with tasks over groups of input channels (see [`Tuning::a_split`]): per
/// super-block of columns, dy's B panels are packed in parallel, then each task computes its
/// channels' rows of the column matrix and adds them into its own planes of `dx`. Each dx
/// element gets its terms in the order of the pixel split with the same super-blocks.
fn backward_data_row_split(
    g: &Conv2dGeom,
    t: &Tuning,
    mk: &Micro,
    dy: &[f32],
    pa: &[f32],
    dx: &mut [f32],
) {
    let p = g.out_h() * g.out_w();
    let khw = g.kh * g.kw;
    let nt = g.n * p;
    dx.par_chunks_mut(g.h * g.w)
        .for_each(|plane| plane.fill(0.0));
    if nt == 0 {
        return;
    }
    // Channel groups whose rows are whole A panels (row c · khw must be a multiple of mr).
    let unit = mk.mr / gcd(mk.mr, khw);
    let units = g.c_in.div_ceil(unit);
    let upt = units.div_ceil(t.min_tasks.max(1)).max(1);
    let nbs = super_cols(t, mk, g.c_out, nt);
    let dxp = SendPtr(dx.as_mut_ptr());
    let mut pb = Vec::new();
    for s0 in (0..nt).step_by(nbs) {
        let s1 = (s0 + nbs).min(nt);
        let cols = s1 - s0;
        pb.resize(mk.packed_b_len(g.c_out, cols), 0.0);
        pb.par_chunks_mut(g.c_out * mk.nr)
            .enumerate()
            .for_each(|(q, dst)| {
                let c0 = s0 + q * mk.nr;
                pack_channels(mk.nr, g.c_out, p, dy, (c0, (c0 + mk.nr).min(s1)), dst);
                to_pairs(mk, dst, g.c_out, Operand::B);
            });
        let pb = &pb;
        (0..units.div_ceil(upt)).into_par_iter().for_each_init(
            || (Vec::new(), Vec::new()),
            |(dcol, segs): &mut (Vec<f32>, Vec<_>), gi| {
                let c0 = gi * upt * unit;
                let c1 = ((gi + 1) * upt * unit).min(g.c_in);
                let (r0, r1) = (c0 * khw, c1 * khw);
                dcol.resize((r1 - r0) * cols, 0.0);
                mk.gemm_packed(
                    r1 - r0,
                    cols,
                    g.c_out,
                    &pa[r0 * g.c_out..],
                    pb,
                    dcol,
                    cols,
                    false,
                );
                segments(g, s0, s1, segs);
                // SAFETY: dcol holds rows r0..r1 over the super-block's columns; channels
                // c0..c1 of every image are this task's alone, inside dx.
                unsafe { col2im_add_raw(g, dcol, (c0, c1), segs, dxp.get(), 0) };
            },
        );
    }
}

/// `dw = conv_backward_weight(x, dy)` (the gradient of `⟨conv(x, w), dy⟩` in `w`);
/// overwritten.
pub fn conv2d_backward_weight(g: &Conv2dGeom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    conv2d_backward_weight_tuned(g, &Tuning::default(), x, dy, dw)
}

/// [`conv2d_backward_weight`] under an explicit work split.
pub fn conv2d_backward_weight_tuned(
    g: &Conv2dGeom,
    t: &Tuning,
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
) {
    conv2d_backward_weight_on(Micro::active(), g, t, x, dy, dw)
}

/// [`conv2d_backward_weight_tuned`] on a given microkernel (see [`conv2d_forward_on`]).
pub fn conv2d_backward_weight_on(
    mk: &Micro,
    g: &Conv2dGeom,
    t: &Tuning,
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
) {
    g.check_lens(x.len(), dw.len(), dy.len(), ["x", "dw", "dy"]);
    if dw.is_empty() {
        return;
    }
    let p = g.out_h() * g.out_w();
    let kk = g.c_in * g.kh * g.kw;
    let nt = g.n * p;
    if nt == 0 {
        dw.fill(0.0);
        return;
    }
    if g.c_out * kk <= t.bw_private {
        return backward_weight_ranges(g, t, mk.for_columns(kk), x, dy, dw);
    }
    // dW column blocks (whole B panels), then output-channel blocks (whole A panels).
    let kb = round_block(
        kk.div_ceil(t.kb_max_blocks.max(1)).max(t.kb_min).min(kk),
        mk.nr,
    );
    let nkb = kk.div_ceil(kb);
    let co_panels = g.c_out.div_ceil(mk.mr);
    let cb = co_panels.div_ceil(t.bw_target_tasks.div_ceil(nkb).clamp(1, co_panels)) * mk.mr;
    let ncb = g.c_out.div_ceil(cb);
    let chunk = t.bw_chunk.max(1);
    let dwp = SendPtr(dw.as_mut_ptr());
    (0..nkb * ncb).into_par_iter().for_each_init(
        || (Vec::new(), Vec::new(), Vec::new(), Vec::new()),
        |(pa, pb, segs, rows): &mut (Vec<f32>, Vec<f32>, _, Vec<f32>), task| {
            let (k0, c0) = ((task / ncb) * kb, (task % ncb) * cb);
            let (k1, c1) = ((k0 + kb).min(kk), (c0 + cb).min(g.c_out));
            for j0 in (0..nt).step_by(chunk) {
                let j1 = (j0 + chunk).min(nt);
                let cols = j1 - j0;
                pa.resize(mk.packed_a_len(c1 - c0, cols), 0.0);
                pb.resize(mk.packed_b_len(cols, k1 - k0), 0.0);
                pack_channels_t(mk, g.c_out, p, dy, (c0, c1), (j0, j1), pa);
                pack_cols_t(g, mk, x, (k0, k1), (j0, j1), segs, rows, pb);
                to_pairs(mk, pa, cols, Operand::A);
                to_pairs(mk, pb, cols, Operand::B);
                // SAFETY: the packed operands have the lengths resized above; C is rows
                // c0..c1, columns k0..k1 of dw (row stride kk): inside dw and owned by this
                // task alone. Later chunks add to the earlier ones in a fixed order.
                unsafe {
                    mk.gemm_packed_raw(
                        c1 - c0,
                        k1 - k0,
                        cols,
                        pa.as_ptr(),
                        pb.as_ptr(),
                        dwp.get().add(c0 * kk + k0),
                        kk,
                        j0 > 0,
                    );
                }
            }
        },
    );
}

/// Backward-weight for small dW over many pixels (the stem: 64 × 147 over 176 k pixels at
/// 128×171): fixed pixel ranges, each packing its dy and im2col columns once for all of dW
/// and summing into its own dW, then the ranges added in order. The block split packed every
/// im2col column once per output-channel block and every dy row once per dW column block, and
/// its 147 columns in 8×48 tiles multiplied 30 % padding.
fn backward_weight_ranges(
    g: &Conv2dGeom,
    t: &Tuning,
    mk: &Micro,
    x: &[f32],
    dy: &[f32],
    dw: &mut [f32],
) {
    let p = g.out_h() * g.out_w();
    let kk = g.c_in * g.kh * g.kw;
    let nt = g.n * p;
    let ranges = t.bw_ranges.max(1);
    let per = nt.div_ceil(ranges);
    let chunk = t.bw_chunk.max(1);
    let len = g.c_out * kk;
    // Zeros: a range past the pixels (tiny inputs) adds nothing.
    let mut parts = vec![0.0f32; ranges * len];
    parts.par_chunks_mut(len).enumerate().for_each_init(
        || (Vec::new(), Vec::new(), Vec::new(), Vec::new()),
        |(pa, pb, segs, rows): &mut (Vec<f32>, Vec<f32>, _, Vec<f32>), (ri, part)| {
            let (a0, a1) = (ri * per, ((ri + 1) * per).min(nt));
            for j0 in (a0..a1).step_by(chunk) {
                let j1 = (j0 + chunk).min(a1);
                let cols = j1 - j0;
                pa.resize(mk.packed_a_len(g.c_out, cols), 0.0);
                pb.resize(mk.packed_b_len(cols, kk), 0.0);
                pack_channels_t(mk, g.c_out, p, dy, (0, g.c_out), (j0, j1), pa);
                pack_cols_t(g, mk, x, (0, kk), (j0, j1), segs, rows, pb);
                to_pairs(mk, pa, cols, Operand::A);
                to_pairs(mk, pb, cols, Operand::B);
                // SAFETY: the packed operands have the lengths resized above; C is this
                // range's own c_out × kk dW (row stride kk). Later chunks add in order.
                unsafe {
                    mk.gemm_packed_raw(
                        g.c_out,
                        kk,
                        cols,
                        pa.as_ptr(),
                        pb.as_ptr(),
                        part.as_mut_ptr(),
                        kk,
                        j0 > a0,
                    );
                }
            }
        },
    );
    let parts = &parts;
    dw.par_chunks_mut(kk).enumerate().for_each(|(co, row)| {
        row.copy_from_slice(&parts[co * kk..][..kk]);
        for ri in 1..ranges {
            for (o, &v) in row.iter_mut().zip(&parts[ri * len + co * kk..][..kk]) {
                *o += v;
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::pack::{segments, Seg};
    use crate::geom::Conv2dGeom;

    /// Segments cover a column range exactly once, in order, one image row at a time.
    #[test]
    fn segments_cover_columns() {
        let g = Conv2dGeom {
            n: 3,
            c_in: 1,
            h: 5,
            w: 7,
            c_out: 1,
            kh: 3,
            kw: 3,
            sh: 2,
            sw: 2,
            ph: 1,
            pw: 1,
        };
        let (ow, p) = (g.out_w(), g.out_h() * g.out_w());
        let mut segs: Vec<Seg> = Vec::new();
        for j0 in 0..3 * p {
            for j1 in j0..=3 * p {
                segments(&g, j0, j1, &mut segs);
                let mut next = j0;
                for s in &segs {
                    assert_eq!(s.col, next);
                    assert_eq!(s.img * p + s.oy * ow + s.ox0, s.col);
                    assert!(s.len >= 1 && s.ox0 + s.len <= ow);
                    next += s.len;
                }
                assert_eq!(next, j1);
            }
        }
    }
}
