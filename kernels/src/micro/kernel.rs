//! One ISA's microkernel ([`Micro`]): its tile shape and functions, packing, and the blocked
//! GEMM over packed panels.

use super::isa::Isa;

/// Tile kernel: `C[0..mr, 0..nr] (+)= A_panel · B_panel` over `kc` steps; C has row stride
/// `rsc` and column stride 1; `accumulate` adds to C, otherwise C is overwritten (its old
/// contents, NaN included, are ignored). Accumulating kernels start their sums from C's
/// values, so a product split into K-blocks gives exactly the bits of one pass, and full and
/// edge tiles do the same arithmetic: results never depend on how a driver blocks or splits.
pub(crate) type TileFn =
    unsafe fn(kc: usize, a: *const f32, b: *const f32, c: *mut f32, rsc: usize, accumulate: bool);

/// Edge-tile kernel: as [`TileFn`], reading and writing only rows `0..m_eff` and columns
/// `0..n_eff` of C (masked loads and stores), with the same arithmetic, so the same bits.
pub(crate) type PartialFn = unsafe fn(
    kc: usize,
    a: *const f32,
    b: *const f32,
    c: *mut f32,
    rsc: usize,
    accumulate: bool,
    m_eff: usize,
    n_eff: usize,
);

/// Transposing packer: `dst[p * w + l] = src[l * ss + p]` for `p < cols`, `l < rows`, and zero
/// for lanes `rows <= l < w`: rows of a matrix (pixels contiguous) become panel steps.
pub(crate) type PackTFn =
    unsafe fn(src: *const f32, ss: usize, rows: usize, cols: usize, dst: *mut f32, w: usize);

/// Largest `mr * nr` of any kernel: the partial-tile buffer size.
pub const MAX_TILE: usize = 32 * 64;

/// One ISA's microkernel and its tile shape.
pub struct Micro {
    pub isa: Isa,
    pub mr: usize,
    pub nr: usize,
    pub(super) tile: TileFn,
    /// Edge tiles straight into C where the ISA has masked loads and stores; else through a
    /// buffer.
    pub(super) partial: Option<PartialFn>,
    pub(super) pack_t: PackTFn,
    /// A bf16 kernel: its panels hold 32-bit pairs of bf16 (K elements `2p`, `2p + 1`), so
    /// a panel of `k` steps uses its first `ceil(k / 2)` steps, and `kc` counts pairs. Drivers
    /// pack f32 panels as for any kernel, then turn them into pairs (`crate::bf16::pairs`).
    pub pairs: bool,
}

impl Micro {
    /// A kernel without masked loads and stores (edge tiles go through a buffer) that packs
    /// with the scalar transposer: the portable and NEON paths.
    pub(crate) const fn plain(isa: Isa, mr: usize, nr: usize, tile: TileFn) -> Micro {
        Micro {
            isa,
            mr,
            nr,
            tile,
            partial: None,
            pack_t: pack_t_scalar,
            pairs: false,
        }
    }

    /// Full tile: `C[mr × nr] (+)= A_panel · B_panel`.
    ///
    /// # Safety
    /// `a` must hold `kc * mr` floats, `b` `kc * nr`, and `c` must be valid for reads and writes
    /// of `mr` rows of `nr` floats at row stride `rsc`, not overlapping `a` or `b`.
    #[inline]
    pub unsafe fn tile(
        &self,
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        rsc: usize,
        accumulate: bool,
    ) {
        (self.tile)(kc, a, b, c, rsc, accumulate)
    }

    /// Edge tile: only rows `0..m_eff` and columns `0..n_eff` of C are read or written.
    /// Same bits as the matching part of a full tile.
    ///
    /// # Safety
    /// As [`Micro::tile`], with `c` valid for `m_eff` rows of `n_eff` floats.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn tile_partial(
        &self,
        kc: usize,
        a: *const f32,
        b: *const f32,
        c: *mut f32,
        rsc: usize,
        m_eff: usize,
        n_eff: usize,
        accumulate: bool,
    ) {
        if m_eff == self.mr && n_eff == self.nr {
            return self.tile(kc, a, b, c, rsc, accumulate);
        }
        if let Some(f) = self.partial {
            return f(kc, a, b, c, rsc, accumulate, m_eff, n_eff);
        }
        // Paths without masked loads and stores (portable, NEON: small tiles) go through a
        // zeroed buffer, since the kernel reads the columns past n_eff when accumulating.
        let mut buf = [0.0f32; MAX_TILE];
        if accumulate {
            for i in 0..m_eff {
                std::ptr::copy_nonoverlapping(
                    c.add(i * rsc),
                    buf.as_mut_ptr().add(i * self.nr),
                    n_eff,
                );
            }
        }
        (self.tile)(kc, a, b, buf.as_mut_ptr(), self.nr, accumulate);
        for i in 0..m_eff {
            std::ptr::copy_nonoverlapping(buf.as_ptr().add(i * self.nr), c.add(i * rsc), n_eff);
        }
    }

    /// Transposing pack: `dst[p * w + l] = src[l * ss + p]` (`p < cols`, `l < rows`), zero
    /// for lanes `rows..w`.
    ///
    /// # Safety
    /// `src` must be readable at `l * ss + p` for those `l`, `p`; `dst` writable for
    /// `cols * w` floats, not overlapping the source; `rows <= w`.
    #[inline]
    pub unsafe fn pack_t(
        &self,
        src: *const f32,
        ss: usize,
        rows: usize,
        cols: usize,
        dst: *mut f32,
        w: usize,
    ) {
        (self.pack_t)(src, ss, rows, cols, dst, w)
    }

    /// Floats of a packed `m × k` A.
    pub fn packed_a_len(&self, m: usize, k: usize) -> usize {
        m.div_ceil(self.mr) * k * self.mr
    }

    /// Floats of a packed `k × n` B.
    pub fn packed_b_len(&self, k: usize, n: usize) -> usize {
        n.div_ceil(self.nr) * k * self.nr
    }

    /// Packs A (`m × k`, element (i, p) at `a[i * rsa + p * csa]`) into `out`
    /// (`packed_a_len(m, k)` floats).
    pub fn pack_a(&self, m: usize, k: usize, a: &[f32], rsa: usize, csa: usize, out: &mut [f32]) {
        if csa == 1 && m > 0 && k > 0 {
            // Rows of A contiguous (the conv weights): an mr-row panel is a transpose of mr
            // rows, done in registers by the ISA's packer instead of lane-by-lane stores.
            assert!(
                out.len() >= self.packed_a_len(m, k),
                "pack: output too short"
            );
            assert!(a.len() >= (m - 1) * rsa + k, "pack: source too short");
            for q in 0..m.div_ceil(self.mr) {
                let rows = self.mr.min(m - q * self.mr);
                // SAFETY: rows q·mr.. (< m) of k floats at stride rsa lie inside `a` (checked
                // above); panel q's k·mr floats lie inside `out`.
                unsafe {
                    self.pack_t(
                        a.as_ptr().add(q * self.mr * rsa),
                        rsa,
                        rows,
                        k,
                        out.as_mut_ptr().add(q * k * self.mr),
                        self.mr,
                    )
                };
            }
            return;
        }
        pack_panels(self.mr, m, k, a, rsa, csa, out)
    }

    /// Packs B (`k × n`, element (p, j) at `b[p * rsb + j * csb]`) into `out`
    /// (`packed_b_len(k, n)` floats).
    pub fn pack_b(&self, k: usize, n: usize, b: &[f32], rsb: usize, csb: usize, out: &mut [f32]) {
        // B's panels run over columns: the same routine with the roles of the strides swapped.
        pack_panels(self.nr, n, k, b, csb, rsb, out)
    }

    /// K-block length for drivers: one `kc × nr` B micro-panel stays in L1 (≈ 36 KiB) while
    /// the tiles of a column of A panels stream past it.
    pub fn kc(&self) -> usize {
        (9216 / self.nr).clamp(64, 1024)
    }

    /// `C (m × n, row stride rsc) (+)= A · B` from packed operands, on the calling thread.
    /// K is blocked internally (bit-exact, see `TileFn`).
    #[allow(clippy::too_many_arguments)]
    pub fn gemm_packed(
        &self,
        m: usize,
        n: usize,
        k: usize,
        pa: &[f32],
        pb: &[f32],
        c: &mut [f32],
        rsc: usize,
        accumulate: bool,
    ) {
        assert!(
            pa.len() >= self.packed_a_len(m, k),
            "gemm_packed: packed A too short"
        );
        assert!(
            pb.len() >= self.packed_b_len(k, n),
            "gemm_packed: packed B too short"
        );
        if m == 0 || n == 0 {
            return;
        }
        assert!(
            c.len() >= (m - 1) * rsc + n && rsc >= n,
            "gemm_packed: C too short"
        );
        // SAFETY: lengths checked above; `c` is borrowed mutably, so nothing else sees it.
        unsafe {
            self.gemm_packed_raw(
                m,
                n,
                k,
                pa.as_ptr(),
                pb.as_ptr(),
                c.as_mut_ptr(),
                rsc,
                accumulate,
            )
        }
    }

    /// [`Micro::gemm_packed`] on raw pointers, for drivers whose tasks write disjoint strided
    /// blocks of one output.
    ///
    /// # Safety
    /// `pa` must hold `packed_a_len(m, k)` floats, `pb` `packed_b_len(k, n)`; `c` must be valid
    /// for reads and writes of `m` rows of `n` floats at row stride `rsc`, touched by no one
    /// else during the call and overlapping neither panel.
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn gemm_packed_raw(
        &self,
        m: usize,
        n: usize,
        k: usize,
        pa: *const f32,
        pb: *const f32,
        c: *mut f32,
        rsc: usize,
        accumulate: bool,
    ) {
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 {
            if !accumulate {
                for i in 0..m {
                    std::ptr::write_bytes(c.add(i * rsc), 0, n);
                }
            }
            return;
        }
        let kc = self.kc();
        let (mp, np) = (m.div_ceil(self.mr), n.div_ceil(self.nr));
        // Panels keep their f32 stride (k steps); a pair kernel reads its ceil(k / 2) pairs.
        let steps = if self.pairs { k.div_ceil(2) } else { k };
        for k0 in (0..steps).step_by(kc) {
            let kb = kc.min(steps - k0);
            for jp in 0..np {
                let j0 = jp * self.nr;
                let nn = self.nr.min(n - j0);
                let b = pb.add(jp * k * self.nr + k0 * self.nr);
                for ip in 0..mp {
                    let i0 = ip * self.mr;
                    let mm = self.mr.min(m - i0);
                    self.tile_partial(
                        kb,
                        pa.add(ip * k * self.mr + k0 * self.mr),
                        b,
                        c.add(i0 * rsc + j0),
                        rsc,
                        mm,
                        nn,
                        accumulate || k0 > 0,
                    );
                }
            }
        }
    }
}

/// Scalar [`PackTFn`]: the reference, and the edges of the SIMD ones.
///
/// # Safety
/// As [`Micro::pack_t`].
pub(crate) unsafe fn pack_t_scalar(
    src: *const f32,
    ss: usize,
    rows: usize,
    cols: usize,
    dst: *mut f32,
    w: usize,
) {
    for p in 0..cols {
        let d = dst.add(p * w);
        for l in 0..rows {
            *d.add(l) = *src.add(l * ss + p);
        }
        if rows < w {
            std::ptr::write_bytes(d.add(rows), 0, w - rows);
        }
    }
}

/// Packs `rows × k` (element (r, p) at `src[r * rs + p * cs]`) into panels of `w` rows:
/// panel q, step p, lane l = row `q * w + l` (zero past `rows`).
fn pack_panels(
    w: usize,
    rows: usize,
    k: usize,
    src: &[f32],
    rs: usize,
    cs: usize,
    out: &mut [f32],
) {
    let panels = rows.div_ceil(w);
    assert!(out.len() >= panels * k * w, "pack: output too short");
    if rows == 0 || k == 0 {
        return;
    }
    assert!(
        src.len() > (rows - 1) * rs + (k - 1) * cs,
        "pack: source too short"
    );
    // SAFETY: every source offset r * rs + p * cs (r < rows, p < k) is inside `src`
    // (checked above) and the output holds `panels * k * w` floats.
    unsafe {
        pack_panels_raw(
            w,
            rows,
            k,
            src.as_ptr(),
            rs as isize,
            cs as isize,
            1.0,
            out.as_mut_ptr(),
        )
    }
}

/// Raw packer behind [`Micro::pack_a`] / [`Micro::pack_b`] and the GEMM driver, scaling by
/// `alpha` on the way. Fast paths for lanes contiguous in memory (a step is one copy) and for
/// steps contiguous (a lane is one sequential read).
///
/// # Safety
/// `src + r * rs + p * cs` must be readable for `r < rows`, `p < k`; `out` must be writable for
/// `rows.div_ceil(w) * k * w` floats and not overlap the source.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn pack_panels_raw(
    w: usize,
    rows: usize,
    k: usize,
    src: *const f32,
    rs: isize,
    cs: isize,
    alpha: f32,
    out: *mut f32,
) {
    for q in 0..rows.div_ceil(w) {
        let dst = out.add(q * k * w);
        let lanes = w.min(rows - q * w);
        let base = src.offset((q * w) as isize * rs);
        if lanes < w {
            for p in 0..k {
                std::ptr::write_bytes(dst.add(p * w + lanes), 0, w - lanes);
            }
        }
        if rs == 1 && alpha == 1.0 {
            // Whole steps of the common lane counts as one fixed-size move each (a memcpy
            // call per step costs more than the copy).
            if lanes == 8 {
                for p in 0..k {
                    (dst.add(p * w) as *mut [f32; 8]).write_unaligned(
                        (base.offset(p as isize * cs) as *const [f32; 8]).read_unaligned(),
                    );
                }
            } else if lanes == 6 {
                for p in 0..k {
                    (dst.add(p * w) as *mut [f32; 6]).write_unaligned(
                        (base.offset(p as isize * cs) as *const [f32; 6]).read_unaligned(),
                    );
                }
            } else {
                for p in 0..k {
                    std::ptr::copy_nonoverlapping(
                        base.offset(p as isize * cs),
                        dst.add(p * w),
                        lanes,
                    );
                }
            }
        } else if rs == 1 {
            for p in 0..k {
                let s = base.offset(p as isize * cs);
                for l in 0..lanes {
                    *dst.add(p * w + l) = alpha * *s.add(l);
                }
            }
        } else if cs == 1 {
            for l in 0..lanes {
                let s = base.offset(l as isize * rs);
                for p in 0..k {
                    *dst.add(p * w + l) = alpha * *s.add(p);
                }
            }
        } else {
            for p in 0..k {
                for l in 0..lanes {
                    *dst.add(p * w + l) = alpha * *base.offset(l as isize * rs + p as isize * cs);
                }
            }
        }
    }
}
