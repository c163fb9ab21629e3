//! Convolution by tiled im2col + GEMM, parallel with rayon.
//!
//! The work is cut into tiles of whole output rows of one image. A tile's column matrix
//! (`c_in*kh*kw` rows × tile pixels) is kept under [`Tuning::col_budget`] floats, so the 7×7 stem
//! at full resolution never materialises its whole 147-row column matrix. A 1×1, stride-1,
//! pad-0 convolution is a plain GEMM on the image and skips packing altogether.
//!
//! Determinism: every tiling and work split below is a function of the geometry only, never
//! of the thread count, and no result is accumulated in a scheduling-dependent order. So all
//! three kernels give bit-identical results for any thread count and run to run (on one
//! machine: matrixmultiply picks its microkernel from the CPU's features).
//! - forward: each output element is one GEMM dot product, written by exactly one task;
//! - backward-data: tiles overlap in the input only with their neighbours, so even tiles run
//!   in parallel first, then odd tiles, and each `dx` element gets its partial sums in a
//!   fixed order;
//! - backward-weight: tasks own disjoint column blocks of `dW` (blocks of im2col rows) and,
//!   when those are few, fixed groups of images; partials are summed in group order.

mod im2col;

use crate::gemm::{sgemm_raw, sgemm_serial};
use crate::Conv2dGeom;
use im2col::{col2im_add_channel, footprint_rows, im2col};
use rayon::prelude::*;

/// Knobs of the tiling plan. [`Tuning::default`] is what the public kernels use; tests
/// shrink it to force many tiles, row blocks and image groups on small shapes. Every
/// setting gives the same results up to rounding (and bit-identical results for any
/// thread count at a fixed setting).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Tuning {
    /// Largest column-matrix tile, in floats.
    pub col_budget: usize,
    /// Tiles aim for at least this many output pixels, so each GEMM has a useful width.
    pub min_tile_pixels: usize,
    /// Forward / backward-data aim for at least this many (image, tile) tasks in total.
    pub min_tasks: usize,
    /// Backward-weight: smallest block of im2col rows (columns of dW) per task ...
    pub kb_min: usize,
    /// ... at most this many such blocks ...
    pub kb_max_blocks: usize,
    /// ... and image groups are added until blocks × groups reaches this many tasks, ...
    pub bw_target_tasks: usize,
    /// ... as long as the per-group partial dW buffers stay under this many floats.
    pub bw_partial_budget: usize,
}

impl Default for Tuning {
    fn default() -> Self {
        Tuning {
            col_budget: 1 << 19, // 2 MiB: a core's L2-to-L3 working set
            min_tile_pixels: 256,
            min_tasks: 8,
            kb_min: 32,
            kb_max_blocks: 16,
            bw_target_tasks: 16,
            bw_partial_budget: 1 << 22, // 16 MiB
        }
    }
}

/// A `*mut f32` that may cross threads. Used only where tasks write provably disjoint
/// elements of one output buffer that no set of `&mut` slices can describe (strided tiles).
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: the pointer is only dereferenced on disjoint elements, see each use.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    // A method (not field access) so closures capture the whole Sync wrapper.
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Output-row tiling of one image plane: `count` tiles of `rows` rows, the last shorter.
#[derive(Clone, Copy, Debug)]
struct RowTiles {
    rows: usize,
    count: usize,
    oh: usize,
}

impl RowTiles {
    /// `col_rows`: rows of the column matrix per tile; `want`: tiles per image wanted for
    /// parallelism. Depends on the geometry only.
    fn new(g: &Conv2dGeom, t: &Tuning, col_rows: usize, want: usize) -> RowTiles {
        let (oh, ow) = (g.out_h(), g.out_w());
        let budget_rows = (t.col_budget / (col_rows.max(1) * ow)).max(1);
        let mut rows = oh.div_ceil(want.max(1));
        rows = rows.min(budget_rows);
        rows = rows.max(t.min_tile_pixels.div_ceil(ow).min(budget_rows));
        // Backward-data needs tiles i and i+2 to read disjoint input rows: a full tile must
        // span at least (kh - sh) / sh output rows. This wins over the memory budget.
        if g.kh > g.sh {
            rows = rows.max((g.kh - g.sh).div_ceil(g.sh));
        }
        let rows = rows.clamp(1, oh);
        RowTiles {
            rows,
            count: oh.div_ceil(rows),
            oh,
        }
    }

    fn range(&self, t: usize) -> (usize, usize) {
        let a = t * self.rows;
        (a, (a + self.rows).min(self.oh))
    }
}

/// 1×1, stride 1, no padding: the image itself is the column matrix.
fn is_pointwise(g: &Conv2dGeom) -> bool {
    g.kh == 1 && g.kw == 1 && g.sh == 1 && g.sw == 1 && g.ph == 0 && g.pw == 0
}

/// `y = conv(x, w)`; `y` is overwritten.
pub fn conv2d_forward(g: &Conv2dGeom, x: &[f32], w: &[f32], y: &mut [f32]) {
    conv2d_forward_tuned(g, &Tuning::default(), x, w, y)
}

/// [`conv2d_forward`] under an explicit tiling plan.
pub fn conv2d_forward_tuned(g: &Conv2dGeom, t: &Tuning, x: &[f32], w: &[f32], y: &mut [f32]) {
    g.check_lens(x.len(), w.len(), y.len(), ["x", "w", "y"]);
    if y.is_empty() {
        return;
    }
    let (oh, ow) = (g.out_h(), g.out_w());
    let p = oh * ow;
    let kk = g.c_in * g.kh * g.kw;
    let x_plane = g.c_in * g.h * g.w;
    let pointwise = is_pointwise(g);
    let tiles = RowTiles::new(g, t, kk, t.min_tasks.div_ceil(g.n));
    let yp = SendPtr(y.as_mut_ptr());

    (0..g.n * tiles.count)
        .into_par_iter()
        .for_each_init(Vec::new, |col: &mut Vec<f32>, task| {
            let (img, tile) = (task / tiles.count, task % tiles.count);
            let (oy0, oy1) = tiles.range(tile);
            let (p0, tp) = (oy0 * ow, (oy1 - oy0) * ow);
            let x_img = &x[img * x_plane..][..x_plane];
            let (b, rsb): (&[f32], usize) = if pointwise {
                (&x_img[p0..], p)
            } else {
                col.resize(kk * tp, 0.0);
                im2col(g, x_img, (0, kk), (oy0, oy1), col);
                (&col[..], tp)
            };
            // SAFETY: A is w (c_out×kk, row-major) and B is in bounds by construction
            // (kk rows of stride rsb, tp columns). C is rows 0..c_out, columns p0..p0+tp of
            // image `img`'s [c_out, p] output: inside `y`, and no other task touches those
            // elements (tasks are distinct (img, tile) pairs).
            unsafe {
                sgemm_raw(
                    g.c_out,
                    kk,
                    tp,
                    1.0,
                    w.as_ptr(),
                    kk as isize,
                    1,
                    b.as_ptr(),
                    rsb as isize,
                    1,
                    0.0,
                    yp.get().add(img * g.c_out * p + p0),
                    p as isize,
                    1,
                );
            }
        });
}

/// `dx = conv_backward_data(dy, w)` (the adjoint of [`conv2d_forward`] in `x`); overwritten.
pub fn conv2d_backward_data(g: &Conv2dGeom, dy: &[f32], w: &[f32], dx: &mut [f32]) {
    conv2d_backward_data_tuned(g, &Tuning::default(), dy, w, dx)
}

/// [`conv2d_backward_data`] under an explicit tiling plan.
pub fn conv2d_backward_data_tuned(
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
    let (oh, ow) = (g.out_h(), g.out_w());
    let p = oh * ow;
    let kk = g.c_in * g.kh * g.kw;
    let plane = g.h * g.w;
    let x_plane = g.c_in * plane;
    let pointwise = is_pointwise(g);
    let tiles = RowTiles::new(g, t, kk, t.min_tasks.div_ceil(g.n));
    if !pointwise {
        // Pixels no window reads (stride > kernel), and the scatter-adds, start from zero.
        dx.par_chunks_mut(plane.max(1)).for_each(|c| c.fill(0.0));
    }
    let dxp = SendPtr(dx.as_mut_ptr());

    // Pointwise tiles write disjoint pixels, so one phase does; otherwise even, then odd.
    let phases: &[usize] = if pointwise { &[0] } else { &[0, 1] };
    let step = if pointwise { 1 } else { 2 };
    for &phase in phases {
        let per_img: Vec<usize> = (phase..tiles.count).step_by(step).collect();
        (0..g.n * per_img.len()).into_par_iter().for_each_init(
            Vec::new,
            |dcol: &mut Vec<f32>, task| {
                let img = task / per_img.len();
                let tile = per_img[task % per_img.len()];
                let (oy0, oy1) = tiles.range(tile);
                let (p0, tp) = (oy0 * ow, (oy1 - oy0) * ow);
                let dy_img = &dy[img * g.c_out * p..][..g.c_out * p];
                if pointwise {
                    // SAFETY: A = wᵀ (kk×c_out, strides 1,kk) and B = dy tile (c_out×tp,
                    // row stride p) are in bounds. C is columns p0..p0+tp of image `img`'s
                    // [c_in, p] gradient: inside `dx` and written by this task only.
                    unsafe {
                        sgemm_raw(
                            kk,
                            g.c_out,
                            tp,
                            1.0,
                            w.as_ptr(),
                            1,
                            kk as isize,
                            dy_img[p0..].as_ptr(),
                            p as isize,
                            1,
                            0.0,
                            dxp.get().add(img * x_plane + p0),
                            p as isize,
                            1,
                        );
                    }
                    return;
                }
                dcol.resize(kk * tp, 0.0);
                sgemm_serial(
                    kk,
                    g.c_out,
                    tp,
                    1.0,
                    w,
                    1,
                    kk as isize,
                    &dy_img[p0..],
                    p as isize,
                    1,
                    0.0,
                    dcol,
                    tp as isize,
                    1,
                );
                let (lo, hi) = footprint_rows(g, oy0, oy1);
                if lo >= hi {
                    return; // the tile reads padding only
                }
                for ci in 0..g.c_in {
                    // SAFETY: rows lo..hi of plane (img, ci) are inside `dx`. Tiles running
                    // in this phase are at least two apart, and RowTiles guarantees that
                    // such tiles have disjoint footprints, so no other live slice overlaps.
                    let band = unsafe {
                        std::slice::from_raw_parts_mut(
                            dxp.get().add(img * x_plane + ci * plane + lo * g.w),
                            (hi - lo) * g.w,
                        )
                    };
                    col2im_add_channel(g, dcol, ci, (oy0, oy1), band, lo);
                }
            },
        );
    }
}

/// `dw = conv_backward_weight(x, dy)` (the gradient of `⟨conv(x, w), dy⟩` in `w`);
/// overwritten.
pub fn conv2d_backward_weight(g: &Conv2dGeom, x: &[f32], dy: &[f32], dw: &mut [f32]) {
    conv2d_backward_weight_tuned(g, &Tuning::default(), x, dy, dw)
}

/// [`conv2d_backward_weight`] under an explicit tiling plan.
pub fn conv2d_backward_weight_tuned(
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
    if g.n == 0 {
        dw.fill(0.0);
        return;
    }
    let (oh, ow) = (g.out_h(), g.out_w());
    let p = oh * ow;
    let kk = g.c_in * g.kh * g.kw;
    let x_plane = g.c_in * g.h * g.w;
    let pointwise = is_pointwise(g);

    // Column blocks of dW (= row blocks of the column matrix), then image groups.
    let nkb = kk
        .div_ceil(t.kb_min.max(1))
        .clamp(1, t.kb_max_blocks.max(1));
    let kb = kk.div_ceil(nkb);
    let nkb = kk.div_ceil(kb);
    let groups =
        g.n.min(t.bw_target_tasks.div_ceil(nkb))
            .min((t.bw_partial_budget / (g.c_out * kk)).max(1))
            .max(1);
    let tiles = RowTiles::new(g, t, kb, 1);

    let partials: Vec<Vec<f32>> = (0..nkb * groups)
        .into_par_iter()
        .map(|task| {
            let (blk, grp) = (task / groups, task % groups);
            let (k0, k1) = (blk * kb, ((blk + 1) * kb).min(kk));
            let kw_blk = k1 - k0;
            let mut acc = vec![0.0f32; g.c_out * kw_blk];
            let mut col = Vec::new();
            let mut beta = 0.0;
            for img in grp * g.n / groups..(grp + 1) * g.n / groups {
                let x_img = &x[img * x_plane..][..x_plane];
                let dy_img = &dy[img * g.c_out * p..][..g.c_out * p];
                for tile in 0..tiles.count {
                    let (oy0, oy1) = tiles.range(tile);
                    let (p0, tp) = (oy0 * ow, (oy1 - oy0) * ow);
                    // B = (rows k0..k1 of the column matrix)ᵀ, tp × kw_blk.
                    let (b, csb): (&[f32], usize) = if pointwise {
                        (&x_img[k0 * p + p0..], p)
                    } else {
                        col.resize(kw_blk * tp, 0.0);
                        im2col(g, x_img, (k0, k1), (oy0, oy1), &mut col);
                        (&col[..], tp)
                    };
                    sgemm_serial(
                        g.c_out,
                        tp,
                        kw_blk,
                        1.0,
                        &dy_img[p0..],
                        p as isize,
                        1,
                        b,
                        1,
                        csb as isize,
                        beta,
                        &mut acc,
                        kw_blk as isize,
                        1,
                    );
                    beta = 1.0;
                }
            }
            acc
        })
        .collect();

    // Reduce: dw[co][k] = sum over groups, in group order, of that block's partial.
    dw.par_chunks_mut(kk).enumerate().for_each(|(co, row)| {
        for blk in 0..nkb {
            let (k0, k1) = (blk * kb, ((blk + 1) * kb).min(kk));
            let wb = k1 - k0;
            let dst = &mut row[k0..k1];
            dst.copy_from_slice(&partials[blk * groups][co * wb..][..wb]);
            for grp in 1..groups {
                let src = &partials[blk * groups + grp][co * wb..][..wb];
                for (d, s) in dst.iter_mut().zip(src) {
                    *d += *s;
                }
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The backward-data phases rely on tiles two apart never reading the same input row,
    /// and every plan must cover the output rows exactly once.
    #[test]
    fn row_tiles_cover_and_two_apart_are_disjoint() {
        let tight = Tuning {
            col_budget: 1,
            min_tile_pixels: 1,
            min_tasks: 1000,
            ..Tuning::default()
        };
        for kh in 1..=8 {
            for sh in 1..=4 {
                for ph in 0..=4 {
                    for h in 1..=40 {
                        if h + 2 * ph < kh {
                            continue;
                        }
                        let g = Conv2dGeom {
                            n: 1,
                            c_in: 3,
                            h,
                            w: 5,
                            c_out: 2,
                            kh,
                            kw: 3,
                            sh,
                            sw: 1,
                            ph,
                            pw: 1,
                        };
                        for t in [tight, Tuning::default()] {
                            let tiles = RowTiles::new(&g, &t, 27, t.min_tasks);
                            let mut next = 0;
                            for i in 0..tiles.count {
                                let (a, b) = tiles.range(i);
                                assert!(a == next && a < b, "{g:?} tile {i}");
                                next = b;
                                if i + 2 < tiles.count {
                                    let (a2, b2) = tiles.range(i + 2);
                                    let (_, hi) = footprint_rows(&g, a, b);
                                    let (lo2, hi2) = footprint_rows(&g, a2, b2);
                                    assert!(hi <= lo2 || lo2 == hi2, "{g:?} tiles {i}, {}", i + 2);
                                }
                            }
                            assert_eq!(next, g.out_h(), "{g:?}");
                        }
                    }
                }
            }
        }
    }
}
