//! Safe single-precision GEMM: `C = alpha * A * B + beta * C`, with `A` m×k, `B` k×n, `C` m×n.
//!
//! Element `(i, j)` of a matrix with row stride `rs` and column stride `cs` lives at offset
//! `i * rs + j * cs` from the start of its slice; every such offset must lie inside the slice
//! (so a negative stride is only usable along an extent of 1). `C`'s strides must not make two
//! of its elements alias.
//!
//! This module is the only one that calls the matrix-multiply engine (`matrixmultiply`,
//! built without its own threading: all parallelism in this crate is rayon's, so nested
//! kernels never oversubscribe the cores). [`sgemm`] splits large products over rayon
//! tasks along `C`'s outer dimension; [`sgemm_serial`] never does. Both give bit-identical
//! results: a split only changes which task computes an element, never the order of its sum.

use rayon::prelude::*;

/// Products below this many flops run on the calling thread: task overhead would dominate.
const PAR_MIN_FLOPS: usize = 1 << 23;
/// Smallest block of `C`'s outer dimension handed to one task.
const PAR_MIN_OUTER: usize = 32;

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

#[allow(clippy::too_many_arguments)]
fn check_all(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    rsa: isize,
    csa: isize,
    b: &[f32],
    rsb: isize,
    csb: isize,
    c: &[f32],
    rsc: isize,
    csc: isize,
) {
    check_extent("A", m, k, rsa, csa, a.len());
    check_extent("B", k, n, rsb, csb, b.len());
    check_extent("C", m, n, rsc, csc, c.len());
    check_no_alias(m, n, rsc, csc);
}

/// `C = alpha * A * B + beta * C`, split over rayon tasks when large.
///
/// With `beta == 0` the previous contents of `C` are ignored (NaNs in it do not propagate).
/// Panics if a slice does not cover its strided extent or `C` self-aliases.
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
    check_all(m, k, n, a, rsa, csa, b, rsb, csb, c, rsc, csc);
    let threads = rayon::current_num_threads();
    let flops = 2usize.saturating_mul(m).saturating_mul(n).saturating_mul(k);
    if threads > 1 && flops >= PAR_MIN_FLOPS {
        // Split C along its outer dimension: blocks of it are then disjoint sub-slices,
        // so the tasks get safe, non-overlapping `&mut` views.
        if m >= 2 * PAR_MIN_OUTER && rsc > 0 && (rsc as usize) >= n * csc.unsigned_abs() {
            par_split(m, 2 * threads, rsc as usize, c, |i0, rows, cb| {
                let a_off = i0 as isize * rsa;
                // check_extent forbids negative strides along extents > 1, so this is >= 0.
                let ab = &a[a_off as usize..];
                sgemm_serial_unchecked(
                    rows, k, n, alpha, ab, rsa, csa, b, rsb, csb, beta, cb, rsc, csc,
                );
            });
            return;
        }
        if n >= 2 * PAR_MIN_OUTER && csc > 0 && (csc as usize) >= m * rsc.unsigned_abs() {
            par_split(n, 2 * threads, csc as usize, c, |j0, cols, cb| {
                let b_off = j0 as isize * csb;
                let bb = &b[b_off as usize..];
                sgemm_serial_unchecked(
                    m, k, cols, alpha, a, rsa, csa, bb, rsb, csb, beta, cb, rsc, csc,
                );
            });
            return;
        }
    }
    sgemm_serial_unchecked(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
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

/// `C = alpha * A * B + beta * C` on the calling thread. Same contract as [`sgemm`].
#[allow(clippy::too_many_arguments)]
pub fn sgemm_serial(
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
    check_all(m, k, n, a, rsa, csa, b, rsb, csb, c, rsc, csc);
    sgemm_serial_unchecked(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
}

/// The one call into the engine. Callers have checked extents and aliasing.
#[allow(clippy::too_many_arguments)]
fn sgemm_serial_unchecked(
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
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the caller checked that all strided offsets of A, B and C lie inside their
    // slices and that C's elements do not alias; `c` is borrowed mutably, so it cannot
    // overlap `a` or `b`.
    unsafe {
        sgemm_raw(
            m,
            k,
            n,
            alpha,
            a.as_ptr(),
            rsa,
            csa,
            b.as_ptr(),
            rsb,
            csb,
            beta,
            c.as_mut_ptr(),
            rsc,
            csc,
        );
    }
}

/// Raw-pointer entry for the crate's own drivers, which write disjoint strided blocks of one
/// output from several tasks (something no set of `&mut` slices can express).
///
/// # Safety
/// All strided offsets of A, B and C must be valid for reads (A, B) and writes (C); C's
/// elements must not alias each other nor overlap A or B, and no other thread may access
/// C's elements during the call.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn sgemm_raw(
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    a: *const f32,
    rsa: isize,
    csa: isize,
    b: *const f32,
    rsb: isize,
    csb: isize,
    beta: f32,
    c: *mut f32,
    rsc: isize,
    csc: isize,
) {
    if m == 0 || n == 0 {
        return;
    }
    matrixmultiply::sgemm(m, k, n, alpha, a, rsa, csa, b, rsb, csb, beta, c, rsc, csc);
}
