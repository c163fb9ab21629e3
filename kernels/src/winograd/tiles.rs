//! Where the tiles lie: the [`Tile`] sizes, the output tiling of one convolution, each tile's
//! input window and the zero-padded input copy, and the register loads of a group of tiles.

#[cfg(target_arch = "x86_64")]
use super::simd;
use super::transform::{Tile2, AMAX, F2, F3, F4, LANES, V, Z};
use crate::geom::Conv2dGeom;
use rayon::prelude::*;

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

pub(super) type S2 = Tile2<F2, F2>;
pub(super) type S4 = Tile2<F4, F4>;
pub(super) type S2x3 = Tile2<F2, F3>;
pub(super) type S4x3 = Tile2<F4, F3>;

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

/// The output tiling of one convolution (forward geometry).
#[derive(Clone, Copy, Debug)]
pub(super) struct Tiles {
    pub(super) mh: usize,
    pub(super) mw: usize,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) ph: usize,
    pub(super) pw: usize,
    pub(super) oh: usize,
    pub(super) ow: usize,
    pub(super) tw: usize,
    pub(super) per_img: usize,
    pub(super) count: usize,
}

impl Tiles {
    pub(super) fn new(g: &Conv2dGeom, mh: usize, mw: usize) -> Tiles {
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
    pub(super) fn locate(&self, t: usize) -> (usize, usize, usize) {
        let (img, r) = (t / self.per_img, t % self.per_img);
        (img, (r / self.tw) * self.mh, (r % self.tw) * self.mw)
    }
}

/// Where one lane's input tile lies in its plane: top-left input coordinate (may be negative
/// in the padding) and whether the whole αh × αw window is inside the image.
#[derive(Clone, Copy, Default)]
pub(super) struct Window {
    pub(super) iy0: isize,
    pub(super) ix0: isize,
    pub(super) interior: bool,
}

impl Window {
    #[inline(always)]
    pub(super) fn new(tl: &Tiles, ah: usize, aw: usize, oy0: usize, ox0: usize) -> Window {
        let iy0 = oy0 as isize - tl.ph as isize;
        let ix0 = ox0 as isize - tl.pw as isize;
        let interior =
            iy0 >= 0 && ix0 >= 0 && iy0 as usize + ah <= tl.h && ix0 as usize + aw <= tl.w;
        Window { iy0, ix0, interior }
    }

    /// Copies the αh × αw window of `plane` (row length `w`, `h` rows; zeros outside) into
    /// `patch[i * αw + j]`. Used for windows that touch the padding.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn fill_patch(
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
pub(super) struct Padded {
    pub(super) data: Vec<f32>,
    pub(super) hp: usize,
    pub(super) wp: usize,
}

impl Padded {
    pub(super) fn new(x: &[f32], planes: usize, tl: &Tiles, ah: usize, aw: usize) -> Padded {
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
    pub(super) fn window(&self, plane: usize, oy0: usize, ox0: usize) -> usize {
        plane * self.hp * self.wp + oy0 * self.wp + ox0
    }

    /// The αh-row window at `off` with its over-read: `(αh - 1) · wp + LANES` floats.
    #[inline(always)]
    pub(super) fn rows(&self, off: usize, ah: usize) -> &[f32] {
        &self.data[off..off + (ah - 1) * self.wp + LANES]
    }
}

/// Floats of the zero tile that lanes past the last tile read: α rows of stride α, plus the
/// over-read of [`load_tiles`] past the last row.
pub(super) const PATCH: usize = (AMAX - 1) * AMAX + LANES;

/// Loads the αh × αw tile of every lane: lane `l` reads `src[l][i * rs[l] + j]`. Each tile row
/// is read as [`LANES`] contiguous floats (whole-vector loads) and the 8 × 8 block of rows is
/// transposed in registers, instead of assembling every vector from scattered lanes.
///
/// # Safety
/// Every `src[l]` must hold at least `(αh - 1) · rs[l] + LANES` floats.
#[inline(always)]
pub(super) unsafe fn load_tiles<const S: bool>(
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
