//! The bf16 forward of a convolution as an implicit GEMM: no im2col panel at all.
//!
//! The input is rounded once into *pair planes*: channels `2c` and `2c + 1` joined into one
//! 32-bit word per pixel (the pair kernels' operand), rows `wq` words apart. Output pixels are
//! counted in *virtual columns* `q = oy · wq + ox` with `ox < wq`, and tap `(ky, kx)` of
//! virtual column `q` reads one word at a fixed offset from `q`, so 16 consecutive virtual
//! columns are 16 consecutive words, loaded in place by the microkernel
//! ([`crate::bf16::OffsetsFn`]) at one offset per K step. The columns with `ox ≥ out_w` are
//! computed and dropped.
//!
//! - Stride 1: one plane per pair, each row `pw` zero words and then its `w` pixels, so the
//!   zeros at the start of a row are both its left padding and the right padding of the row
//!   before (`wq = w + pw` for a 3×3 kernel), with `ph` zero rows above and below; tap
//!   `(ky, kx)` reads word `q + ky · wq + kx` (1 column of every `wq` dropped).
//! - Small planes, where whole vectors of virtual columns would be mostly dropped (4×6, 2×3):
//!   the tile turns round ([`Route::Pixels`]): 6 output pixels down, each one's input word
//!   broadcast, and 64 output channels across the lanes, so no column is dropped; the output
//!   is stored pixel by pixel. 15–20 % faster than the pair panels on ResNet34's 4×6 and 2×3
//!   layers (256 channels at 4×6, batch 32: 1.38–1.40 ms against 1.64–1.70). Its tiles lie
//!   within an output row where that wastes at most 15 % of their rows (4×6: one tile per
//!   row), and a tile runs only the kernel rows that read the input for one of its output rows,
//!   as oneDNN does: the border rows of a 4×6 plane skip a third of K, 1/6 of the layer
//!   (512 channels at 4×6, batch 32, 2 threads, weights prepared: 3.9–4.2 ms against
//!   4.5–5.0, alternated).
//! - Stride `s > 1`: the padded input split into phases (`s × s`, fewer where the kernel is
//!   smaller): phase `(a, b)` holds padded pixel `(r·s + a, c·s + b)` at `(r, c)`, so tap
//!   `(ky, kx)` reads phase `(ky mod s, kx mod s)` at `q + (ky / s) · wq + kx / s`, with
//!   `wq = out_w + (kw − 1) / s` (a 3×3/2 layer drops 1 column of every `wq`, a 1×1/2 none).
//!
//! By columns K runs by channel pairs, then taps: step `p = c · kh · kw + tap` pairs channels
//! `2c`, `2c + 1` at one tap, the high half first (as every pair kernel), so the nine steps of
//! a 3×3 kernel read the same few cache lines of one plane. By pixels it runs by kernel row,
//! then channel pair, then kernel column (`p = (ky · cp + c) · kw + kx`), so that the kernel
//! rows a tile skips are a range at either end of K. An odd `c_in`'s missing channel is `+0`
//! in the weights and `−0` in the input (`+0 × −0` leaves each sum unchanged). Each output is
//! one kernel call's sum from +0 over K (by pixels, its tile's kernel rows: the tiles are
//! fixed by the geometry), so the bits depend on neither the work split nor the thread count, and the portable and AVX512-BF16 kernels agree to the bit.
//!
//! The im2col route packs a B panel per tap and pixel block from a rounded copy of the input:
//! on layer 1 at 128×171 that packing took 54 % of the forward, the kernel 35 %.

use super::pack_pairs::{pair_planes_row, pair_planes_row_strided, round_row, simd_for};
use crate::bf16::{offsets_kernel, pixels_kernel, OFFSETS_MR as MR, PIX_MR};
use crate::geom::Conv2dGeom;
use crate::micro::Micro;
use crate::par::SendPtr;
use rayon::prelude::*;

/// Vectors of 16 virtual columns per kernel call.
const NV: usize = 3;
/// The B pad of an odd `c_in`'s last pair (its low half): `−0`.
const PAD_LO: u32 = 0x8000;

/// Output channels per block of the [`Route::Pixels`] kernel.
const LANES: usize = 64;

/// How the implicit GEMM lays out its tile.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Route {
    /// Output channels down `MR` rows, 48 virtual columns across the lanes (B loaded in
    /// place): for planes that fill whole vectors ([`pays`]).
    Columns,
    /// `PIX_MR` output pixels down (each row's input word broadcast), 64 output channels
    /// across the lanes: no dropped columns, for small planes ([`pixels_pay`]).
    Pixels,
}

/// The route a forward of `g` takes, if any.
pub(crate) fn route(g: &Conv2dGeom) -> Option<Route> {
    match fits(g) {
        true if pays(g) => Some(Route::Columns),
        true if pixels_pay(g) => Some(Route::Pixels),
        _ => None,
    }
}

/// Whether a forward on pair kernel `mk` runs here (by [`route`]).
pub(crate) fn applies(g: &Conv2dGeom, mk: &Micro) -> bool {
    mk.pairs && route(g).is_some()
}

/// Whether [`Route::Pixels`] pays: an odd channel count's pad at every tap and the output
/// channels padded to blocks of 64 each add at most 15 %.
pub(crate) fn pixels_pay(g: &Conv2dGeom) -> bool {
    let khw = g.kh * g.kw;
    let pairs = g.c_in.div_ceil(2) * khw * 100 <= (g.c_in * khw).div_ceil(2) * 115;
    pairs && g.c_out > 0 && g.c_out.div_ceil(LANES) * LANES * 100 <= g.c_out * 115
}

/// Whether the route works for `g`: padding below the kernel size.
pub(crate) fn fits(g: &Conv2dGeom) -> bool {
    g.ph < g.kh && g.pw < g.kw
}

/// Whether it beats the pair panels: where the dropped columns and an odd channel count's
/// pad at every tap add at most 15 % to the multiplies. Alternated against the panels on
/// ResNet34's 3×3 stride-1 layers (AMD EPYC lscpu family 26 model 2, 2 threads, inference):
/// planes of 8×11 and larger (2–9 % dropped) took 14–34 % less time (256 channels at 8×11,
/// batch 32: 3.8 ms against 5.5; layer 1 at 128×171: 4.7 against 6.1). On 4×6 planes (33 %
/// dropped) the first version, then with 2 padding columns per row, lost 10–20 % (256
/// channels: 1.52 ms against 1.32); the 7×7/2 stem's 3 channels (a third more multiplies as
/// pairs at every tap) took 8.6–8.9 ms against 5.9–6.1. The strided 3×3 and 1×1 layers run
/// within a few per cent of the panels either way.
pub(crate) fn pays(g: &Conv2dGeom) -> bool {
    let khw = g.kh * g.kw;
    let useful = g.out_h() * g.out_w() * (g.c_in * khw).div_ceil(2);
    let done = virtual_columns(g) * g.c_in.div_ceil(2) * khw;
    useful > 0 && done * 100 <= useful * 115
}

/// Virtual columns the forward of `g` computes per image, rounded up to whole vectors (the
/// multiplies it does are these times `c_out · c_in · kh · kw`).
pub(crate) fn virtual_columns(g: &Conv2dGeom) -> usize {
    (g.out_h() * Layout::of(g).wq).div_ceil(16) * 16
}

/// Where the pair planes put the input (see the module docs).
#[derive(Clone, Copy)]
struct Layout {
    /// Phases down and across (1 × 1 at stride 1).
    pa: usize,
    pb: usize,
    /// Rows and row stride of a phase plane.
    hq: usize,
    wq: usize,
}

impl Layout {
    fn of(g: &Conv2dGeom) -> Layout {
        match (g.sh, g.sw) {
            (1, 1) => Layout {
                pa: 1,
                pb: 1,
                hq: g.h + 2 * g.ph,
                wq: g.w + g.pw.max(g.kw - 1 - g.pw),
            },
            (sh, sw) => Layout {
                pa: sh.min(g.kh),
                pb: sw.min(g.kw),
                hq: g.out_h() + (g.kh - 1) / sh,
                wq: g.out_w() + (g.kw - 1) / sw,
            },
        }
    }

    fn plane(&self) -> usize {
        self.hq * self.wq
    }

    /// Words per channel pair (all its phases).
    fn group(&self) -> usize {
        self.pa * self.pb * self.plane()
    }

    /// Tap `(ky, kx)`'s offset inside a pair's group.
    fn tap(&self, g: &Conv2dGeom, ky: usize, kx: usize) -> usize {
        let phase = (ky % g.sh) * self.pb + kx % g.sw;
        phase * self.plane() + (ky / g.sh) * self.wq + kx / g.sw
    }
}

/// Pair words of bf16 weights: panels of `height` rows, then step `p = channel / 2 · taps +
/// tap`, then row; rows past `rows` and the pad of an odd channel count are +0. `fill(row, buf)`
/// writes a row's bf16 values into `buf` (channel-major, `chans × taps`), so the flipped
/// kernel of a backward-data needs no copy of the weights.
fn pack_rows(
    rows: usize,
    chans: usize,
    (kh, kw): (usize, usize),
    route: Route,
    fill: impl Fn(usize, &mut [u16], &mut Vec<f32>) + Sync,
) -> Vec<f32> {
    let (taps, height) = (kh * kw, height(route));
    let cp = chans.div_ceil(2);
    let kp = taps * cp;
    let mut out = vec![0f32; rows.div_ceil(height) * kp * height];
    if kp == 0 {
        return out;
    }
    // Pair c's tap t goes to step at[t * cp + c] (a table: the division per word cost more
    // than the rest of the packing).
    let at: Vec<usize> = (0..taps * cp)
        .map(|i| step(route, cp, (kh, kw), i % cp, i / cp))
        .collect();
    out.par_chunks_mut(kp * height).enumerate().for_each_init(
        || (vec![0u16; 2 * cp * taps], Vec::new()),
        |(buf, tmp): &mut (Vec<u16>, Vec<f32>), (rb, panel)| {
            for r in 0..height.min(rows - rb * height) {
                fill(rb * height + r, &mut buf[..chans * taps], tmp);
                // The pad channel of an odd count: +0.
                buf[chans * taps..].fill(0);
                for t in 0..taps {
                    for c in 0..cp {
                        let (hi, lo) = (buf[2 * c * taps + t], buf[(2 * c + 1) * taps + t]);
                        let wd = (hi as u32) << 16 | lo as u32;
                        panel[at[t * cp + c] * height + r] = f32::from_bits(wd);
                    }
                }
            }
        },
    );
    out
}

/// The K step of channel pair `c` at tap `t` (of `cp` pairs, a `kh × kw` kernel): by columns,
/// pair then tap; by pixels, kernel row, then pair, then column, so that a tile whose rows of
/// output all read padding at a kernel row runs a shorter contiguous K range.
fn step(r: Route, cp: usize, (kh, kw): (usize, usize), c: usize, t: usize) -> usize {
    match r {
        Route::Columns => c * kh * kw + t,
        Route::Pixels => (t / kw) * cp * kw + c * kw + t % kw,
    }
}

/// The panel height of a route's packed weights.
fn height(r: Route) -> usize {
    match r {
        Route::Columns => MR,
        Route::Pixels => LANES,
    }
}

/// The route of `g` for packing and running: [`route`]'s, [`Route::Columns`] where `g` only
/// [`fits`] (tests run both on any shape).
fn route_or_columns(g: &Conv2dGeom) -> Route {
    route(g).unwrap_or(Route::Columns)
}

/// The forward's packed weights of `g` (`w`: c_out × c_in × kh × kw) for its route, scaled
/// per output channel by `scale` before rounding.
pub(crate) fn pack_weights(
    mk: &Micro,
    g: &Conv2dGeom,
    w: &[f32],
    scale: Option<&[f32]>,
) -> Vec<f32> {
    pack_weights_on(route_or_columns(g), mk, g, w, scale)
}

fn pack_weights_on(
    r: Route,
    mk: &Micro,
    g: &Conv2dGeom,
    w: &[f32],
    scale: Option<&[f32]>,
) -> Vec<f32> {
    assert_eq!(w.len(), g.w_len(), "implicit conv: w");
    let simd = simd_for(mk);
    let kk = g.c_in * g.kh * g.kw;
    let fill = |co: usize, d: &mut [u16], tmp: &mut Vec<f32>| {
        let src = &w[co * kk..][..kk];
        match scale {
            Some(sc) => {
                tmp.clear();
                tmp.extend(src.iter().map(|&v| v * sc[co]));
                round_row(tmp, d, simd);
            }
            None => round_row(src, d, simd),
        }
    };
    pack_rows(g.c_out, g.c_in, (g.kh, g.kw), r, fill)
}

/// The packed weights of the forward that computes `g`'s backward-data (`g` itself, not the
/// transposed geometry): rows `ci`, channels `co`, the kernel flipped in both axes.
pub(crate) fn pack_flipped(mk: &Micro, g: &Conv2dGeom, w: &[f32]) -> Vec<f32> {
    let r = route_or_columns(&super::transposed::transposed(g));
    pack_flipped_on(r, mk, g, w)
}

fn pack_flipped_on(r: Route, mk: &Micro, g: &Conv2dGeom, w: &[f32]) -> Vec<f32> {
    assert_eq!(w.len(), g.w_len(), "implicit conv: w");
    let simd = simd_for(mk);
    let khw = g.kh * g.kw;
    let mut wb = vec![0u16; w.len()];
    wb.par_chunks_mut(4096)
        .zip(w.par_chunks(4096))
        .for_each(|(d, s)| round_row(s, d, simd));
    let fill = |ci: usize, d: &mut [u16], _: &mut Vec<f32>| {
        for (co, dc) in d.chunks_exact_mut(khw).enumerate() {
            let src = &wb[(co * g.c_in + ci) * khw..][..khw];
            for (o, &v) in dc.iter_mut().zip(src.iter().rev()) {
                *o = v;
            }
        }
    };
    pack_rows(g.c_in, g.c_out, (g.kh, g.kw), r, fill)
}

/// Length of route `r`'s packed weights for forward geometry `g` ([`pack_weights`], or
/// [`pack_flipped`] of the layer whose backward-data `g` is).
fn packed_len(r: Route, g: &Conv2dGeom) -> usize {
    let h = height(r);
    g.c_out.div_ceil(h) * g.kh * g.kw * g.c_in.div_ceil(2) * h
}

/// The input as pair planes (see the module docs): per image, per channel pair, its phases.
struct PairPlanes {
    v: Vec<u32>,
    cp: usize,
    lay: Layout,
}

impl PairPlanes {
    fn new(g: &Conv2dGeom, mk: &Micro, x: &[f32]) -> PairPlanes {
        assert_eq!(x.len(), g.x_len(), "implicit conv: x");
        let (cp, lay) = (g.c_in.div_ceil(2), Layout::of(g));
        let (plane, nph) = (lay.plane(), lay.pa * lay.pb);
        let simd = simd_for(mk);
        // Past the last plane: the last tile's dropped columns read up to `kw + 15` words on.
        let slack = g.kw + 16;
        let mut v = vec![0u32; g.n * cp * nph * plane + slack];
        let (h, w, hw) = (g.h, g.w, g.h * g.w);
        if plane > 0 {
            v[..g.n * cp * nph * plane]
                .par_chunks_mut(plane)
                .enumerate()
                .for_each(|(i, d)| {
                    let (img, c0, ph) = (i / (cp * nph), 2 * (i / nph % cp), i % nph);
                    let has_lo = c0 + 1 < g.c_in;
                    if !has_lo {
                        d.fill(PAD_LO);
                    }
                    let src = |c: usize| &x[(img * g.c_in + c) * hw..][..hw];
                    if g.sh == 1 && g.sw == 1 {
                        for y in 0..h {
                            let row = |c: usize| &src(c)[y * w..][..w];
                            let dst = &mut d[(y + g.ph) * lay.wq + g.pw..][..w];
                            pair_planes_row(row(c0), has_lo.then(|| row(c0 + 1)), dst, simd);
                        }
                        return;
                    }
                    // Phase (a, b): padded pixel (r·sh + a, c·sw + b) at (r, c).
                    let (a, b) = (ph / lay.pb, ph % lay.pb);
                    // Columns c whose input column c·sw + b − pw lies in 0..w.
                    let c_lo = g.pw.saturating_sub(b).div_ceil(g.sw);
                    let c_hi = lay.wq.min((w + g.pw - b).div_ceil(g.sw));
                    for r in 0..lay.hq {
                        let iy = r * g.sh + a;
                        if iy < g.ph || iy - g.ph >= h || c_lo >= c_hi {
                            continue;
                        }
                        let row = |c: usize| &src(c)[(iy - g.ph) * w..][..w];
                        let start = c_lo * g.sw + b - g.pw;
                        let dst = &mut d[r * lay.wq + c_lo..r * lay.wq + c_hi];
                        let lo = has_lo.then(|| row(c0 + 1));
                        pair_planes_row_strided(row(c0), lo, start, g.sw, dst, simd);
                    }
                });
        }
        PairPlanes { v, cp, lay }
    }
}

/// `y = conv(x, w)` for `g` on pair kernel `mk` (where it [`fits`]), `pa` from
/// [`pack_weights`] (or [`pack_flipped`] of the layer whose backward-data `g` is).
pub(crate) fn forward(mk: &Micro, g: &Conv2dGeom, pa: &[f32], x: &[f32], y: &mut [f32]) {
    forward_on(route_or_columns(g), mk, g, pa, x, y)
}

fn forward_on(r: Route, mk: &Micro, g: &Conv2dGeom, pa: &[f32], x: &[f32], y: &mut [f32]) {
    assert!(mk.pairs && fits(g), "implicit conv: geometry");
    assert_eq!(pa.len(), packed_len(r, g), "implicit conv: packed weights");
    assert_eq!(y.len(), g.y_len(), "implicit conv: y");
    if y.is_empty() {
        return;
    }
    let xp = PairPlanes::new(g, mk, x);
    let khw = g.kh * g.kw;
    // Step p's offset from a tile's first word: channel pair, then the tap's shift.
    let mut offs = vec![0u32; khw * xp.cp];
    for c in 0..xp.cp {
        for t in 0..khw {
            let o = c * xp.lay.group() + xp.lay.tap(g, t / g.kw, t % g.kw);
            offs[step(r, xp.cp, (g.kh, g.kw), c, t)] =
                u32::try_from(o).expect("implicit conv: plane offsets past 32 bits");
        }
    }
    match r {
        Route::Columns => by_columns(mk, g, &xp, &offs, pa, y),
        Route::Pixels => by_pixels(mk, g, &xp, &offs, pa, y),
    }
}

/// How [`Route::Pixels`] cuts an image's output pixels into tiles of up to `PIX_MR`: within
/// each output row where that wastes at most 15 % of the rows (so the tiles of the border rows
/// skip the kernel rows that read padding), else straight across rows (2×3 planes).
#[derive(Clone, Copy)]
struct PixelTiles {
    g: Conv2dGeom,
    ow: usize,
    pix: usize,
    per_row: Option<usize>,
}

impl PixelTiles {
    fn of(g: &Conv2dGeom) -> PixelTiles {
        let ow = g.out_w();
        let per_row = ow.div_ceil(PIX_MR);
        PixelTiles {
            g: *g,
            ow,
            pix: g.out_h() * ow,
            per_row: (per_row * PIX_MR * 100 <= ow * 115).then_some(per_row),
        }
    }

    /// Tiles per image.
    fn count(&self) -> usize {
        match self.per_row {
            Some(n) => self.pix / self.ow.max(1) * n,
            None => self.pix.div_ceil(PIX_MR),
        }
    }

    /// Tile `i`'s first pixel (in the plane) and pixel count.
    fn tile(&self, i: usize) -> (usize, usize) {
        match self.per_row {
            Some(n) => {
                let (oy, ox) = (i / n, (i % n) * PIX_MR);
                (oy * self.ow + ox, PIX_MR.min(self.ow - ox))
            }
            None => (i * PIX_MR, PIX_MR.min(self.pix - i * PIX_MR)),
        }
    }

    /// The kernel rows `lo..hi` the tile of `cnt` pixels from `p0` runs: from the first that
    /// reads the input (not its padding) for one of its output rows to the last. Output row
    /// `oy` reads kernel rows `ph − oy·sh .. h + ph − oy·sh` (clipped to the kernel), both
    /// ends falling with `oy`, so the range runs from the last row's start to the first row's
    /// end (rows between that none reads, where the input is shorter than the stride, still
    /// run: their taps read padding).
    fn kernel_rows(&self, p0: usize, cnt: usize) -> (usize, usize) {
        let g = &self.g;
        let lo = |oy: usize| g.ph.saturating_sub(oy * g.sh).min(g.kh);
        let hi = |oy: usize| (g.h + g.ph).saturating_sub(oy * g.sh).min(g.kh);
        (lo((p0 + cnt - 1) / self.ow), hi(p0 / self.ow))
    }
}

/// The multiplies [`Route::Pixels`] does for `g` over `out_h · out_w · kh` pixel-rows of
/// steps: whole tiles of `PIX_MR` pixels, each over the kernel rows that read the input.
pub(crate) fn pixels_work(g: &Conv2dGeom) -> f64 {
    let tiles = PixelTiles::of(g);
    let done: usize = (0..tiles.count())
        .map(|i| {
            let (p0, cnt) = tiles.tile(i);
            let (a, b) = tiles.kernel_rows(p0, cnt);
            PIX_MR * (b - a)
        })
        .sum();
    done as f64 / (tiles.pix * g.kh).max(1) as f64
}

/// [`Route::Pixels`]: tiles of up to `PIX_MR` output pixels ([`PixelTiles`]) by 64 output
/// channels, over the K range of the kernel rows that read the input
/// ([`PixelTiles::kernel_rows`]); each output is written once, from its tile's buffer.
fn by_pixels(mk: &Micro, g: &Conv2dGeom, xp: &PairPlanes, offs: &[u32], pa: &[f32], y: &mut [f32]) {
    let (ow, pix) = (g.out_w(), g.out_h() * g.out_w());
    let (kp, wq, group) = (offs.len(), xp.lay.wq, xp.lay.group());
    let tiles = PixelTiles::of(g);
    let per_img = tiles.count();
    // Steps per kernel row (the K order is kernel row first).
    let per_ky = kp / g.kh;
    let reach = offs.iter().copied().max().unwrap_or(0) as usize;
    let kernel = pixels_kernel(mk);
    let yp = SendPtr(y.as_mut_ptr());
    let xv = &xp.v;
    (0..g.n * per_img).into_par_iter().for_each(|ti| {
        let (img, (p0, cnt)) = (ti / per_img, tiles.tile(ti % per_img));
        // A short tile repeats its last pixel (computed, not stored).
        let at = |r: usize| {
            let q = p0 + r.min(cnt - 1);
            img * xp.cp * group + (q / ow) * wq + q % ow
        };
        assert!(
            at(cnt - 1) + reach < xv.len(),
            "implicit conv: reads past the planes"
        );
        let (ky0, ky1) = tiles.kernel_rows(p0, cnt);
        let (s0, steps) = (ky0 * per_ky, (ky1 - ky0) * per_ky);
        // SAFETY: every row's reads, at its pixel's word plus at most the largest offset, lie
        // inside `xv` (asserted).
        let rows: [*const u32; PIX_MR] = std::array::from_fn(|r| unsafe { xv.as_ptr().add(at(r)) });
        let mut buf = [0f32; PIX_MR * LANES];
        for cb in 0..g.c_out.div_ceil(LANES) {
            // SAFETY: block cb holds kp × 64 words, of which steps s0 .. s0 + steps run; the
            // rows as above; buf holds PIX_MR rows of 64 floats.
            unsafe {
                kernel(
                    steps,
                    rows.as_ptr(),
                    offs.as_ptr().add(s0),
                    pa.as_ptr().add((cb * kp + s0) * LANES).cast(),
                    buf.as_mut_ptr(),
                    LANES,
                    false,
                );
            }
            for j in 0..LANES.min(g.c_out - cb * LANES) {
                let plane = (img * g.c_out + cb * LANES + j) * pix;
                for r in 0..cnt {
                    // SAFETY: pixel p0 + r of plane (img, co) lies inside y, and only this
                    // tile writes it.
                    unsafe { *yp.get().add(plane + p0 + r) = buf[r * LANES + j] };
                }
            }
        }
    });
}

/// [`Route::Columns`]: tiles of `MR` output channels by up to 48 virtual columns.
fn by_columns(
    mk: &Micro,
    g: &Conv2dGeom,
    xp: &PairPlanes,
    offs: &[u32],
    pa: &[f32],
    y: &mut [f32],
) {
    let (oh, ow) = (g.out_h(), g.out_w());
    let (kp, wq, group) = (offs.len(), xp.lay.wq, xp.lay.group());
    let vcols = oh * wq;
    let per_img = vcols.div_ceil(16 * NV);
    let kernel = offsets_kernel(mk);
    let simd = simd_for(mk);
    let yp = SendPtr(y.as_mut_ptr());
    let (xv, pa) = (&xp.v, pa);
    (0..g.n * per_img).into_par_iter().for_each(|ti| {
        let (img, q0) = (ti / per_img, (ti % per_img) * 16 * NV);
        let nv = (vcols - q0).div_ceil(16).min(NV);
        let q1 = (q0 + 16 * nv).min(vcols);
        let mut buf = [0f32; MR * 16 * NV];
        let mut segs = [(0usize, 0usize, 0usize); 16 * NV];
        let nseg = runs(q0, q1, wq, ow, &mut segs);
        let b0 = img * xp.cp * group + q0;
        assert!(
            b0 + 16 * nv + offs[kp - 1] as usize <= xv.len(),
            "implicit conv: reads past the planes"
        );
        for rb in 0..g.c_out.div_ceil(MR) {
            // SAFETY: panel rb holds kp × MR words; every step reads 16·nv words at
            // b0 + offs[p] ≤ b0 + offs[kp − 1] (offsets grow with p), inside `xv` (asserted);
            // buf holds MR rows of 16·NV floats.
            unsafe {
                kernel(
                    nv,
                    kp,
                    pa.as_ptr().add(rb * kp * MR).cast(),
                    xv.as_ptr().add(b0),
                    offs.as_ptr(),
                    buf.as_mut_ptr(),
                    16 * NV,
                    false,
                );
            }
            for r in 0..MR.min(g.c_out - rb * MR) {
                let co = rb * MR + r;
                let row = &buf[r * 16 * NV..][..16 * NV];
                for &(col, at, len) in &segs[..nseg] {
                    // SAFETY: the run lies inside plane (img, co) of y (`runs`), and only
                    // this tile writes its virtual columns.
                    unsafe {
                        copy_run(
                            &row[col..col + len],
                            yp.get().add((img * g.c_out + co) * oh * ow + at),
                            simd,
                        )
                    };
                }
            }
        }
    });
}

/// The output runs of virtual columns `q0..q1` (rows `wp` apart, the first `ow` of each
/// kept) as `(column in the tile, pixel in the plane, length)`; returns their count.
fn runs(q0: usize, q1: usize, wp: usize, ow: usize, out: &mut [(usize, usize, usize)]) -> usize {
    let (mut q, mut n) = (q0, 0);
    while q < q1 {
        let (oy, ox) = (q / wp, q % wp);
        if ox >= ow {
            q = (oy + 1) * wp;
            continue;
        }
        let len = (ow - ox).min(q1 - q);
        out[n] = (q - q0, oy * ow + ox, len);
        n += 1;
        q += len;
    }
    n
}

/// `dst[..src.len()] = src`, inline (a run is a few dozen floats: a `memcpy` call per run
/// cost more than the copy).
///
/// # Safety
/// `dst` is valid for `src.len()` writes and does not overlap `src`.
unsafe fn copy_run(src: &[f32], dst: *mut f32, simd: bool) {
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: `simd` is only set with AVX-512F, BW and VL; forwarded contract.
        return unsafe { copy_run_avx512(src, dst) };
    }
    let _ = simd;
    for (i, &v) in src.iter().enumerate() {
        // SAFETY: i < src.len() (the contract).
        unsafe { *dst.add(i) = v };
    }
}

/// [`copy_run`], 16 floats per masked move.
///
/// # Safety
/// AVX-512F; as [`copy_run`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn copy_run_avx512(src: &[f32], dst: *mut f32) {
    use core::arch::x86_64::*;
    let mut t = 0;
    while t < src.len() {
        let left = src.len() - t;
        let m: __mmask16 = if left >= 16 {
            0xFFFF
        } else {
            (1u16 << left) - 1
        };
        // SAFETY: the lanes under `m` lie inside `src` and the run of `dst`.
        unsafe {
            let v = _mm512_maskz_loadu_ps(m, src.as_ptr().add(t));
            _mm512_mask_storeu_ps(dst.add(t), m, v);
        }
        t += 16;
    }
}

#[cfg(test)]
mod tests;
