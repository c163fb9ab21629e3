//! Safe single-precision GEMM: `C = alpha * A * B + beta * C`, with `A` m×k, `B` k×n, `C` m×n.
//!
//! Element `(i, j)` of a matrix with row stride `rs` and column stride `cs` lives at offset
//! `i * rs + j * cs` from the start of its slice; every such offset must lie inside the slice
//! (so a negative stride is only usable along an extent of 1). `C`'s strides must not make two
//! of its elements alias.
//!
//! A product is described once, by a [`Gemm`] (shape, scalars, the strided inputs [`MatRef`])
//! and the output [`MatMut`]; [`sgemm`] is the BLAS-style flat-argument form of [`Gemm::run`].
//!
//! The engine is our own blocked driver over the active microkernel ([`crate::micro`]); it
//! never threads by itself: all parallelism in this crate is rayon's, so nested kernels never
//! oversubscribe the cores. [`Gemm::run`] splits large products over rayon tasks along `C`'s
//! outer dimension; [`Gemm::run_serial`] never does. Both give bit-identical results: a split
//! only changes which task computes an element, never the order of its sum (K is never split).

use crate::micro::{pack_panels_raw, Micro};
use rayon::prelude::*;

/// Products below this many flops run on the calling thread: task overhead would dominate.
const PAR_MIN_FLOPS: usize = 1 << 23;
/// Smallest block of `C`'s outer dimension handed to one task.
const PAR_MIN_OUTER: usize = 32;

/// A read-only strided matrix: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a> {
    pub data: &'a [f32],
    pub rs: isize,
    pub cs: isize,
}

impl<'a> MatRef<'a> {
    pub fn new(data: &'a [f32], rs: isize, cs: isize) -> Self {
        Self { data, rs, cs }
    }

    /// The same storage read as the transpose.
    fn t(self) -> Self {
        Self::new(self.data, self.cs, self.rs)
    }

    /// The view starting at element `(i, j)`; that offset must be non-negative.
    fn from(self, i: usize, j: usize) -> Self {
        let off = i as isize * self.rs + j as isize * self.cs;
        Self::new(&self.data[off as usize..], self.rs, self.cs)
    }
}

/// The strided output matrix, same layout rule as [`MatRef`].
#[derive(Debug)]
pub struct MatMut<'a> {
    pub data: &'a mut [f32],
    pub rs: isize,
    pub cs: isize,
}

impl<'a> MatMut<'a> {
    pub fn new(data: &'a mut [f32], rs: isize, cs: isize) -> Self {
        Self { data, rs, cs }
    }

    /// Offset of element `(i, j)`; callers have checked it is inside the slice.
    fn at(&self, i: usize, j: usize) -> usize {
        (i as isize * self.rs + j as isize * self.cs) as usize
    }
}

/// One product `C = alpha * A * B + beta * C` but for its output: `A` is m×k, `B` k×n.
///
/// With `beta == 0` the previous contents of `C` are ignored (NaNs in it do not propagate).
#[derive(Clone, Copy, Debug)]
pub struct Gemm<'a> {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub alpha: f32,
    pub a: MatRef<'a>,
    pub b: MatRef<'a>,
    pub beta: f32,
}

/// `C = alpha * A * B + beta * C` from BLAS-style flat arguments: [`Gemm::run`].
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: &[f32],
    rsa: isize,
    csa: isize,
    b: &[f32],
    rsb: isize,
    csb: isize,
    beta: f32,
    c: &mut [f32],
    rsc: isize,
    csc: isize,
) {
    let (a, b) = (MatRef::new(a, rsa, csa), MatRef::new(b, rsb, csb));
    let g = Gemm {
        m,
        k,
        n,
        alpha,
        a,
        b,
        beta,
    };
    g.run(MatMut::new(c, rsc, csc));
}

/// Panics unless every element offset `i*rs + j*cs` (i < rows, j < cols) is inside `len`.
fn check_extent(name: &str, rows: usize, cols: usize, rs: isize, cs: isize, len: usize) {
    if rows == 0 || cols == 0 {
        return;
    }
    let span = |ext: usize, s: isize| -> (i128, i128) {
        let d = (ext as i128 - 1) * s as i128;
        (d.min(0), d.max(0))
    };
    let (rlo, rhi) = span(rows, rs);
    let (clo, chi) = span(cols, cs);
    let lo = rlo + clo;
    let hi = rhi + chi;
    assert!(
        lo >= 0,
        "sgemm: {name} ({rows}x{cols}, strides {rs},{cs}) reaches before the start of its slice"
    );
    assert!(
        hi < len as i128,
        "sgemm: {name} ({rows}x{cols}, strides {rs},{cs}) needs {} elements, slice has {len}",
        hi + 1
    );
}

/// Panics if two distinct elements of an m×n matrix with these strides share an offset.
/// Accepts the layouts where one dimension is strictly outside the other (row- or
/// column-major with any padding), which is what matrixmultiply supports in practice.
fn check_no_alias(m: usize, n: usize, rs: isize, cs: isize) {
    if m == 0 || n == 0 {
        return;
    }
    let (ars, acs) = (rs.unsigned_abs(), cs.unsigned_abs());
    let ok = match (m > 1, n > 1) {
        (false, false) => true,
        (true, false) => ars != 0,
        (false, true) => acs != 0,
        (true, true) => {
            (acs != 0 && ars >= acs.saturating_mul(n)) || (ars != 0 && acs >= ars.saturating_mul(m))
        }
    };
    assert!(
        ok,
        "sgemm: C ({m}x{n}) with strides {rs},{cs} would write some elements twice"
    );
}

impl Gemm<'_> {
    /// Panics if a slice does not cover its strided extent or `C` self-aliases.
    fn check(&self, c: &MatMut) {
        let (m, k, n) = (self.m, self.k, self.n);
        check_extent("A", m, k, self.a.rs, self.a.cs, self.a.data.len());
        check_extent("B", k, n, self.b.rs, self.b.cs, self.b.data.len());
        check_extent("C", m, n, c.rs, c.cs, c.data.len());
        check_no_alias(m, n, c.rs, c.cs);
    }

    /// Computes the product into `c`, split over rayon tasks when large.
    /// Panics if a slice does not cover its strided extent or `C` self-aliases.
    pub fn run(&self, c: MatMut) {
        self.check(&c);
        let (m, n) = (self.m, self.n);
        let (rsc, csc) = (c.rs, c.cs);
        let threads = rayon::current_num_threads();
        let flops = 2usize
            .saturating_mul(m)
            .saturating_mul(n)
            .saturating_mul(self.k);
        if threads > 1 && flops >= PAR_MIN_FLOPS {
            // Split C along its outer dimension: blocks of it are then disjoint sub-slices,
            // so the tasks get safe, non-overlapping `&mut` views. `check` forbids negative
            // strides along extents > 1, so the inputs' block offsets are >= 0.
            if m >= 2 * PAR_MIN_OUTER && rsc > 0 && (rsc as usize) >= n * csc.unsigned_abs() {
                par_split(m, 2 * threads, rsc as usize, c.data, |i0, rows, cb| {
                    let a = self.a.from(i0, 0);
                    let block = Gemm {
                        m: rows,
                        a,
                        ..*self
                    };
                    block.run_unchecked(MatMut::new(cb, rsc, csc));
                });
                return;
            }
            if n >= 2 * PAR_MIN_OUTER && csc > 0 && (csc as usize) >= m * rsc.unsigned_abs() {
                par_split(n, 2 * threads, csc as usize, c.data, |j0, cols, cb| {
                    let b = self.b.from(0, j0);
                    let block = Gemm {
                        n: cols,
                        b,
                        ..*self
                    };
                    block.run_unchecked(MatMut::new(cb, rsc, csc));
                });
                return;
            }
        }
        self.run_unchecked(c);
    }

    /// Computes the product into `c` on the calling thread. Same contract as [`Gemm::run`].
    pub fn run_serial(&self, c: MatMut) {
        self.check(&c);
        self.run_unchecked(c);
    }

    /// The engine, for callers that have run [`Gemm::check`] on this product and `c` (or on
    /// one that contains it).
    fn run_unchecked(&self, c: MatMut) {
        let (m, k, n) = (self.m, self.k, self.n);
        let (alpha, beta) = (self.alpha, self.beta);
        if m == 0 || n == 0 {
            return;
        }
        if c.cs != 1 && n > 1 {
            if c.rs == 1 || m == 1 {
                // Column-major C: compute Cᵀ = Bᵀ Aᵀ, whose rows are C's columns.
                let (a, b) = (self.b.t(), self.a.t());
                let gt = Gemm {
                    m: n,
                    n: m,
                    a,
                    b,
                    ..*self
                };
                return gt.run_unchecked(MatMut::new(c.data, c.cs, c.rs));
            }
            // Both strides non-unit (rare): through a contiguous copy of C.
            let mut tmp = vec![0.0f32; m * n];
            if beta != 0.0 {
                for i in 0..m {
                    for j in 0..n {
                        tmp[i * n + j] = c.data[c.at(i, j)];
                    }
                }
            }
            self.run_unchecked(MatMut::new(&mut tmp, n as isize, 1));
            for i in 0..m {
                for j in 0..n {
                    c.data[c.at(i, j)] = tmp[i * n + j];
                }
            }
            return;
        }
        // C is row-major with row stride rsc (non-negative when m > 1: checked by the callers).
        let rsc = if m > 1 { c.rs as usize } else { 0 };
        let rows = (0..m).map(|i| i * rsc..i * rsc + n);
        let accumulate = if beta == 0.0 {
            false
        } else {
            if beta != 1.0 {
                (rows.clone()).for_each(|r| c.data[r].iter_mut().for_each(|v| *v *= beta));
            }
            true
        };
        if k == 0 || alpha == 0.0 {
            if !accumulate {
                rows.for_each(|r| c.data[r].fill(0.0));
            }
            return;
        }
        // SAFETY: the caller checked that all strided offsets of A, B and C lie inside their
        // slices and that C's elements do not alias; `c` is borrowed mutably, so it cannot
        // overlap `a` or `b`.
        unsafe { blocked(Micro::active(), self, c.data.as_mut_ptr(), rsc, accumulate) };
    }
}

/// Runs `f(start, len, c_block)` over blocks of an outer dimension of `outer` entries with
/// stride `stride` in `c`, in parallel. `c_block` starts at entry `start`.
fn par_split<F>(outer: usize, parts: usize, stride: usize, c: &mut [f32], f: F)
where
    F: Fn(usize, usize, &mut [f32]) + Sync,
{
    let block = outer.div_ceil(parts).max(PAR_MIN_OUTER);
    let mut pieces: Vec<(usize, usize, &mut [f32])> = Vec::new();
    let mut rest = c;
    let mut start = 0;
    while start < outer {
        let len = block.min(outer - start);
        // The last block keeps the whole tail (its final row may be shorter than `stride`).
        let cut = if start + len < outer {
            len * stride
        } else {
            rest.len()
        };
        let (piece, tail) = std::mem::take(&mut rest).split_at_mut(cut);
        pieces.push((start, len, piece));
        rest = tail;
        start += len;
    }
    pieces
        .into_par_iter()
        .for_each(|(s, len, piece)| f(s, len, piece));
}

/// Rows of A packed per block: the `mc × kc` A block stays in L2 while B's panels pass.
const MC: usize = 192;
/// Columns of B packed per block (`kc × nc` floats: about 2 MiB, shared cache).
const NC: usize = 2688;

thread_local! {
    /// Packing buffers, kept per thread so small products allocate nothing.
    static SCRATCH: std::cell::Cell<(Vec<f32>, Vec<f32>)> = const { std::cell::Cell::new((Vec::new(), Vec::new())) };
}

/// BLIS-style driver: `C (m × n, row stride rsc, unit column stride) (+)= alpha A B`.
/// Loops: columns of C in NC blocks, K in `kc` blocks (B block packed), rows in MC blocks
/// (A block packed, scaled by alpha), then microkernel tiles. Every element's sum runs over K
/// in order from C's value (or zero), so results do not depend on the blocking.
///
/// # Safety
/// All strided offsets of `g`'s A and B lie inside their slices; `c` is valid for writes of
/// the m × n row-major block described, which no other thread accesses during the call.
unsafe fn blocked(mk: &Micro, g: &Gemm, c: *mut f32, rsc: usize, accumulate: bool) {
    let (m, k, n, alpha) = (g.m, g.k, g.n, g.alpha);
    let kc = mk.kc();
    let mc = MC.div_ceil(mk.mr) * mk.mr;
    let nc = NC.div_ceil(mk.nr) * mk.nr;
    let (mut pa, mut pb) = SCRATCH.take();
    let la = mk.packed_a_len(m.min(mc), k.min(kc));
    let lb = mk.packed_b_len(k.min(kc), n.min(nc));
    if pa.len() < la {
        pa.resize(la, 0.0);
    }
    if pb.len() < lb {
        pb.resize(lb, 0.0);
    }
    for j0 in (0..n).step_by(nc) {
        let nb = nc.min(n - j0);
        for k0 in (0..k).step_by(kc) {
            let kb = kc.min(k - k0);
            // B's block is packed as panels of Bᵀ's rows (B's columns).
            pack_block(mk.nr, g.b.t(), (j0, k0), (nb, kb), 1.0, &mut pb);
            for i0 in (0..m).step_by(mc) {
                let mb = mc.min(m - i0);
                pack_block(mk.mr, g.a, (i0, k0), (mb, kb), alpha, &mut pa);
                mk.gemm_packed_raw(
                    mb,
                    nb,
                    kb,
                    pa.as_ptr(),
                    pb.as_ptr(),
                    c.add(i0 * rsc + j0),
                    rsc,
                    accumulate || k0 > 0,
                );
            }
        }
    }
    SCRATCH.set((pa, pb));
}

/// Packs the `rows × depth` block of `src` whose first element is `(r0, c0)` into panels of
/// `w` rows, scaled by `alpha` (the layout of [`pack_panels_raw`]).
///
/// # Safety
/// The block's strided offsets lie inside `src`, and `out` holds the packed block.
unsafe fn pack_block(
    w: usize,
    src: MatRef,
    (r0, c0): (usize, usize),
    (rows, depth): (usize, usize),
    alpha: f32,
    out: &mut [f32],
) {
    let first = src
        .data
        .as_ptr()
        .offset(r0 as isize * src.rs + c0 as isize * src.cs);
    pack_panels_raw(
        w,
        rows,
        depth,
        first,
        src.rs,
        src.cs,
        alpha,
        out.as_mut_ptr(),
    );
}
