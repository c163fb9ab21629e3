//! Safe single-precision GEMM: `C = alpha * A * B + beta * C`, with `A` m×k, `B` k×n, `C` m×n.
//!
//! Element `(i, j)` of a matrix with row stride `rs` and column stride `cs` lives at offset
//! `i * rs + j * cs` from the start of its slice; every such offset must lie inside the slice
//! (so a negative stride is only usable along an extent of 1). `C`'s strides must not make two
//! of its elements alias.
//!
//! The engine is our own blocked driver over the active microkernel ([`crate::micro`]); it
//! never threads by itself: all parallelism in this crate is rayon's, so nested kernels never
//! oversubscribe the cores. [`sgemm`] splits large products over rayon tasks along `C`'s outer
//! dimension; [`sgemm_serial`] never does. Both give bit-identical results: a split only
//! changes which task computes an element, never the order of its sum (K is never split).

use crate::micro::{pack_panels_raw, Micro};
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
    if csc != 1 && n > 1 {
        if rsc == 1 || m == 1 {
            // Column-major C: compute Cᵀ = Bᵀ Aᵀ, whose rows are C's columns.
            return sgemm_raw(n, k, m, alpha, b, csb, rsb, a, csa, rsa, beta, c, csc, rsc);
        }
        // Both strides non-unit (rare): through a contiguous copy of C.
        let mut tmp = vec![0.0f32; m * n];
        let at = |i: usize, j: usize| c.offset(i as isize * rsc + j as isize * csc);
        if beta != 0.0 {
            for i in 0..m {
                for j in 0..n {
                    tmp[i * n + j] = *at(i, j);
                }
            }
        }
        sgemm_raw(
            m,
            k,
            n,
            alpha,
            a,
            rsa,
            csa,
            b,
            rsb,
            csb,
            beta,
            tmp.as_mut_ptr(),
            n as isize,
            1,
        );
        for i in 0..m {
            for j in 0..n {
                *at(i, j) = tmp[i * n + j];
            }
        }
        return;
    }
    // C is row-major with row stride rsc (non-negative when m > 1: checked by the callers).
    let rsc = if m > 1 { rsc as usize } else { 0 };
    let row = |i: usize| std::slice::from_raw_parts_mut(c.add(i * rsc), n);
    let accumulate = if beta == 0.0 {
        false
    } else {
        if beta != 1.0 {
            (0..m).for_each(|i| row(i).iter_mut().for_each(|v| *v *= beta));
        }
        true
    };
    if k == 0 || alpha == 0.0 {
        if !accumulate {
            (0..m).for_each(|i| row(i).fill(0.0));
        }
        return;
    }
    blocked(
        Micro::active(),
        m,
        k,
        n,
        alpha,
        a,
        rsa,
        csa,
        b,
        rsb,
        csb,
        c,
        rsc,
        accumulate,
    );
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
/// As [`sgemm_raw`], with C row-major as described.
#[allow(clippy::too_many_arguments)]
unsafe fn blocked(
    mk: &Micro,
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
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
) {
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
            pack_panels_raw(
                mk.nr,
                nb,
                kb,
                b.offset(k0 as isize * rsb + j0 as isize * csb),
                csb,
                rsb,
                1.0,
                pb.as_mut_ptr(),
            );
            for i0 in (0..m).step_by(mc) {
                let mb = mc.min(m - i0);
                pack_panels_raw(
                    mk.mr,
                    mb,
                    kb,
                    a.offset(i0 as isize * rsa + k0 as isize * csa),
                    rsa,
                    csa,
                    alpha,
                    pa.as_mut_ptr(),
                );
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
