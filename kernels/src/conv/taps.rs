//! Forward convolution as one GEMM per kernel tap, over only the output pixels whose tap reads
//! inside the image. On small planes most of a 3×3 kernel's taps read padding (layer4 of
//! ResNet34 at 64×85 input: 2×3 pixels, 48 % of the im2col matrix is zeros); the im2col GEMM
//! multiplies those zeros, this one skips them.
//!
//! `y = Σ_tap W_tap · X_tap` in tap order, where `W_tap` (c_out × c_in) holds that tap of every
//! kernel and `X_tap` the input pixels the tap reads for the valid output pixels, packed
//! straight from `x` (no bounds checks: every read is inside the image). Tasks own blocks of
//! output channels; each sums its channels' taps in a fixed order into its own buffer, so the
//! bits are independent of the thread count.

use crate::geom::Conv2dGeom;
use crate::micro::Micro;
use crate::par::SendPtr;
use rayon::prelude::*;

/// Output rows `lo..hi` (or columns) whose tap `k` reads inside `0..len`.
fn valid(out: usize, len: usize, k: usize, s: usize, p: usize) -> (usize, usize) {
    let off = k as isize - p as isize; // input = o·s + off
    let ceil_div = |a: isize, b: isize| (a + b - 1).div_euclid(b);
    let lo = ceil_div(-off, s as isize).clamp(0, out as isize);
    let hi = ceil_div(len as isize - off, s as isize).clamp(lo, out as isize);
    (lo as usize, hi as usize)
}

/// Share of the im2col matrix's entries that read inside the image.
pub(crate) fn valid_fraction(g: &Conv2dGeom) -> f64 {
    let (oh, ow) = (g.out_h(), g.out_w());
    let ry: usize = (0..g.kh)
        .map(|k| {
            let (a, b) = valid(oh, g.h, k, g.sh, g.ph);
            b - a
        })
        .sum();
    let rx: usize = (0..g.kw)
        .map(|k| {
            let (a, b) = valid(ow, g.w, k, g.sw, g.pw);
            b - a
        })
        .sum();
    (ry * rx) as f64 / ((g.kh * oh) * (g.kw * ow)) as f64
}

/// Whether the forward pass takes this path: a kernel with several taps, at most 90 % of its
/// reads inside the image, and weights of at least 1 MiB (below that the im2col path's extra
/// work is small and its single GEMM cheaper to set up).
pub fn pays(g: &Conv2dGeom) -> bool {
    g.kh * g.kw > 1 && g.c_out * g.c_in * g.kh * g.kw >= 1 << 18 && valid_fraction(g) <= 0.9
}

/// One tap's valid output pixels: rows `y0..y1`, columns `x0..x1` of every image.
#[derive(Clone, Copy)]
struct Tap {
    ky: usize,
    kx: usize,
    y0: usize,
    y1: usize,
    x0: usize,
    x1: usize,
}

impl Tap {
    fn cols(&self, n: usize) -> usize {
        n * (self.y1 - self.y0) * (self.x1 - self.x0)
    }

    /// The kernel this tap's GEMM runs on: its column count decides (layer4 at 64×85 has taps
    /// of 64 and 128 columns, a third and an eighth padding in 48-wide tiles). Every kernel
    /// sums over K in order, so the choice changes no bit.
    fn micro<'a>(&self, mk: &'a Micro, n: usize) -> &'a Micro {
        mk.for_columns(self.cols(n))
    }
}

/// A convolution by taps: its geometry, the microkernel, and the least number of blocks of
/// output channels (forward) or input channels (backward-data) its tasks own (fewer if the
/// channels are few).
#[derive(Clone, Copy)]
pub(crate) struct ByTaps<'a> {
    g: &'a Conv2dGeom,
    mk: &'a Micro,
    min_tasks: usize,
}

impl<'a> ByTaps<'a> {
    pub(crate) fn new(g: &'a Conv2dGeom, mk: &'a Micro, min_tasks: usize) -> Self {
        ByTaps { g, mk, min_tasks }
    }

    /// `y = conv(x, w)` (each output channel's kernel scaled by `scale` if given), by taps.
    pub(crate) fn forward(&self, x: &[f32], w: &[f32], scale: Option<&[f32]>, y: &mut [f32]) {
        let pa = pack_weights(self.g, self.mk, w, scale);
        self.forward_packed(x, &pa, y);
    }

    /// [`ByTaps::forward`] on weights packed by [`pack_weights`].
    pub(crate) fn forward_packed(&self, x: &[f32], pa: &[f32], y: &mut [f32]) {
        let ByTaps { g, mk, min_tasks } = *self;
        let (oh, ow) = (g.out_h(), g.out_w());
        let p = oh * ow;
        let pa_len = mk.packed_a_len(g.c_out, g.c_in);
        assert_eq!(
            pa.len(),
            packed_len(g, mk),
            "taps: packed weights of another shape"
        );
        let taps = tap_list(g);
        // Packed X_tap for every tap, panels in parallel.
        let (pb, pb_off) = pack_tap_b(mk, &taps, g.n, g.c_in, |tp, nr, (c0, c1), dst| {
            if c1 - c0 < nr {
                dst.fill(0.0);
            }
            for_each_run(tp, (c0, c1), |c, img, oy, ox, len| {
                // A run of columns along one output row.
                let iy = oy * g.sh + tp.ky - g.ph;
                let ix = ox * g.sw + tp.kx - g.pw;
                for ci in 0..g.c_in {
                    let src = &x[((img * g.c_in + ci) * g.h + iy) * g.w + ix..];
                    let d = &mut dst[ci * nr + c - c0..][..len];
                    if g.sw == 1 {
                        assert!(src.len() >= len);
                        // SAFETY: both runs hold `len` floats (checked / sliced just above).
                        unsafe { super::pack::copy_short(src.as_ptr(), d.as_mut_ptr(), len) };
                    } else {
                        for (t, o) in d.iter_mut().enumerate() {
                            *o = src[t * g.sw];
                        }
                    }
                }
            });
        });
        // Tasks over blocks of output channels; tap (img, row yy, run) adds into output pixel j.
        let ops = TapGemms {
            mk,
            taps: &taps,
            n: g.n,
            rows: g.c_out,
            k: g.c_in,
            pa,
            pa_len,
            pb: &pb,
            pb_off: &pb_off,
            plane: p,
            kw: g.kw,
        };
        ops.run(min_tasks, y, |tp, img, yy, run, acc| {
            let j = img * p + (tp.y0 + yy) * ow + tp.x0;
            for (o, &v) in acc[j..j + run.len()].iter_mut().zip(run) {
                *o += v;
            }
        });
    }

    /// `dx = conv_backward_data(dy, w)` by taps (the adjoint of [`ByTaps::forward`]): per tap,
    /// `dX_tap = W_tapᵀ · dY_tap` over the tap's valid output pixels, added into the input pixels
    /// the tap read. Tasks own blocks of input channels; each adds its taps in a fixed order.
    pub(crate) fn backward_data(&self, dy: &[f32], w: &[f32], dx: &mut [f32]) {
        let ByTaps { g, mk, min_tasks } = *self;
        let (oh, ow) = (g.out_h(), g.out_w());
        let hw = g.h * g.w;
        let taps = tap_list(g);
        let pa = pack_weights_t(g, mk, w);
        let pa_len = mk.packed_a_len(g.c_in, g.c_out);
        // Packed dY_tap for every tap (c_out steps), panels in parallel.
        let (pb, pb_off) = pack_tap_b(mk, &taps, g.n, g.c_out, |tp, nr, (c0, c1), dst| {
            for_each_run(tp, (c0, c1), |c, img, oy, ox, len| {
                for co in 0..g.c_out {
                    let src = &dy[((img * g.c_out + co) * oh + oy) * ow + ox..][..len];
                    let d = &mut dst[co * nr + c - c0..][..len];
                    // SAFETY: both runs are `len` floats long (sliced just above).
                    unsafe { super::pack::copy_short(src.as_ptr(), d.as_mut_ptr(), len) };
                }
            });
        });
        // Tasks over blocks of input channels; tap (img, row yy, run) adds into the input pixels
        // it read.
        let ops = TapGemms {
            mk,
            taps: &taps,
            n: g.n,
            rows: g.c_in,
            k: g.c_out,
            pa: &pa,
            pa_len,
            pb: &pb,
            pb_off: &pb_off,
            plane: hw,
            kw: g.kw,
        };
        ops.run(min_tasks, dx, |tp, img, yy, run, acc| {
            let iy = (tp.y0 + yy) * g.sh + tp.ky - g.ph;
            let ix = tp.x0 * g.sw + tp.kx - g.pw;
            let row = &mut acc[img * hw + iy * g.w..][..g.w];
            for (t, &v) in run.iter().enumerate() {
                row[ix + t * g.sw] += v;
            }
        });
    }
}

/// Floats of [`pack_weights`]' result.
pub(crate) fn packed_len(g: &Conv2dGeom, mk: &Micro) -> usize {
    g.kh * g.kw * mk.packed_a_len(g.c_out, g.c_in)
}

/// The packed `W_tap` of every tap (each output channel's kernel scaled by `scale` if given):
/// what [`ByTaps::forward_packed`] multiplies; depends on the weights and the kernel shape only.
pub(crate) fn pack_weights(
    g: &Conv2dGeom,
    mk: &Micro,
    w: &[f32],
    scale: Option<&[f32]>,
) -> Vec<f32> {
    let (khw, mr) = (g.kh * g.kw, mk.mr);
    // Packed W_tap for every tap (tap-major), one pass over w: panel q of tap t at
    // t·pa_len + q·c_in·mr.
    let co_panels = g.c_out.div_ceil(mr);
    let pa_len = mk.packed_a_len(g.c_out, g.c_in);
    // Every element is written below (padding lanes by pack_t's zeros), so the buffer starts
    // uninitialised and takes its length once written: no 9 MB memset on layer4.
    let mut pa: Vec<f32> = Vec::with_capacity(khw * pa_len);
    let pap = SendPtr(pa.as_mut_ptr());
    (0..co_panels)
        .into_par_iter()
        .for_each_init(Vec::new, |tmp: &mut Vec<f32>, q| {
            let lanes = mr.min(g.c_out - q * mr);
            let f: Vec<f32> = (0..mr)
                .map(|l| match scale {
                    Some(s) if l < lanes => s[q * mr + l],
                    _ => 1.0,
                })
                .collect();
            tmp.resize(khw * mr, 0.0);
            let base = &w[q * mr * g.c_in * khw..];
            for ci in 0..g.c_in {
                // The mr kernels' taps at step ci, transposed in registers: tmp[t·mr + l].
                assert!(base.len() >= (lanes - 1) * g.c_in * khw + (ci + 1) * khw);
                // SAFETY: rows l < lanes of khw floats at stride c_in·khw from ci·khw lie in
                // `base` (checked just above); tmp holds khw·mr floats.
                unsafe {
                    mk.pack_t(
                        base.as_ptr().add(ci * khw),
                        g.c_in * khw,
                        lanes,
                        khw,
                        tmp.as_mut_ptr(),
                        mr,
                    )
                };
                for (t, step) in tmp.chunks_exact(mr).enumerate() {
                    let dst = t * pa_len + (q * g.c_in + ci) * mr;
                    if scale.is_none() && mr == 8 {
                        // SAFETY: as below, the 8 lanes of one step.
                        unsafe {
                            (pap.get().add(dst) as *mut [f32; 8]).write_unaligned(
                                (step.as_ptr() as *const [f32; 8]).read_unaligned(),
                            )
                        };
                        continue;
                    }
                    for (l, (&v, &fl)) in step.iter().zip(&f).enumerate() {
                        let v = if scale.is_some() { v * fl } else { v };
                        // SAFETY: panel q of tap t, step ci, lane l: inside `pa`, and panel q is
                        // this task's alone.
                        unsafe { *pap.get().add(dst + l) = v };
                    }
                }
            }
        });
    // SAFETY: the loop above wrote all khw · pa_len floats (every tap, panel, step and lane).
    unsafe { pa.set_len(khw * pa_len) };
    pa
}

/// The taps with at least one valid output pixel, in kernel order.
fn tap_list(g: &Conv2dGeom) -> Vec<Tap> {
    let (oh, ow) = (g.out_h(), g.out_w());
    (0..g.kh)
        .flat_map(|ky| (0..g.kw).map(move |kx| (ky, kx)))
        .filter_map(|(ky, kx)| {
            let (y0, y1) = valid(oh, g.h, ky, g.sh, g.ph);
            let (x0, x1) = valid(ow, g.w, kx, g.sw, g.pw);
            (y1 > y0 && x1 > x0).then_some(Tap {
                ky,
                kx,
                y0,
                y1,
                x0,
                x1,
            })
        })
        .collect()
}

/// Offsets of each tap's packed panels (`k` steps each) in one buffer, and the total.
fn panel_offsets(mk: &Micro, taps: &[Tap], n: usize, k: usize) -> (Vec<usize>, usize) {
    let mut off = Vec::with_capacity(taps.len());
    let mut total = 0;
    for tp in taps {
        off.push(total);
        total += tp.micro(mk, n).packed_b_len(k, tp.cols(n));
    }
    (off, total)
}

/// The packed `W_tapᵀ` (c_in × c_out) of every tap, tap-major: panel q (input channels
/// q·mr..) of tap t at t·pa_len + q·c_out·mr. What [`ByTaps::backward_data`] multiplies.
fn pack_weights_t(g: &Conv2dGeom, mk: &Micro, w: &[f32]) -> Vec<f32> {
    let (khw, mr) = (g.kh * g.kw, mk.mr);
    let ci_panels = g.c_in.div_ceil(mr);
    let pa_len = mk.packed_a_len(g.c_in, g.c_out);
    // Every element is written below (padding lanes by pack_t's zeros).
    let mut pa: Vec<f32> = Vec::with_capacity(khw * pa_len);
    let pap = SendPtr(pa.as_mut_ptr());
    // Tasks over groups of 2 panels, output channels inside: each output channel's taps for
    // the group's input channels are one contiguous run of w (a panel per task walking all
    // output channels would read w at a stride of c_in·khw floats, past what prefetchers
    // follow). This pass is bound by memory (layer 4: 9.4 MB read and written per call, as
    // long as its GEMMs); measured in the network at 64×85, layer 4 per call: groups of 8
    // panels 3.1–3.4 ms, of 2 2.3–2.5 ms, of 32 (two tasks, no slack) 2.2–2.6 ms.
    const GROUP: usize = 2;
    (0..ci_panels.div_ceil(GROUP))
        .into_par_iter()
        .for_each_init(Vec::new, |tmp: &mut Vec<f32>, gi| {
            tmp.resize(khw * mr, 0.0);
            for co in 0..g.c_out {
                for q in gi * GROUP..((gi + 1) * GROUP).min(ci_panels) {
                    let lanes = mr.min(g.c_in - q * mr);
                    let src = &w[(co * g.c_in + q * mr) * khw..][..lanes * khw];
                    if mr == 8 && khw == 9 && lanes == 8 {
                        // 3×3 kernels, full panel: a fixed 8 × 9 transpose (the general
                        // transposing packer does the ninth tap as a scalar edge; measured
                        // 0.3 ms less per layer-4 call).
                        let s: &[f32; 72] = src.try_into().expect("72 floats");
                        for t in 0..9 {
                            let v: [f32; 8] = std::array::from_fn(|l| s[l * 9 + t]);
                            let dst = t * pa_len + (q * g.c_out + co) * 8;
                            // SAFETY: as below: panel q of tap t, step co, this task's.
                            unsafe { (pap.get().add(dst) as *mut [f32; 8]).write_unaligned(v) };
                        }
                        continue;
                    }
                    // SAFETY: `src` holds the lanes' khw taps at stride khw; tmp holds
                    // khw·mr floats.
                    unsafe { mk.pack_t(src.as_ptr(), khw, lanes, khw, tmp.as_mut_ptr(), mr) };
                    for (t, step) in tmp.chunks_exact(mr).enumerate() {
                        let dst = t * pa_len + (q * g.c_out + co) * mr;
                        // SAFETY: panel q of tap t, step co: mr floats inside the capacity,
                        // this task's alone (its panels).
                        unsafe {
                            if mr == 8 {
                                (pap.get().add(dst) as *mut [f32; 8]).write_unaligned(
                                    (step.as_ptr() as *const [f32; 8]).read_unaligned(),
                                );
                            } else {
                                std::ptr::copy_nonoverlapping(
                                    step.as_ptr(),
                                    pap.get().add(dst),
                                    mr,
                                );
                            }
                        }
                    }
                }
            }
        });
    // SAFETY: all khw · pa_len floats were written above.
    unsafe { pa.set_len(khw * pa_len) };
    pa
}

/// The packed B operand of every tap (`k` steps per panel, [`panel_offsets`]' layout) and
/// each tap's offset in it; panels are written in parallel, `fill(tap, nr, (c0, c1), panel)`
/// writing columns `c0..c1` of the tap's `k · nr`-float panel (zero on entry).
fn pack_tap_b<F>(mk: &Micro, taps: &[Tap], n: usize, k: usize, fill: F) -> (Vec<f32>, Vec<usize>)
where
    F: Fn(&Tap, usize, (usize, usize), &mut [f32]) + Sync,
{
    let (pb_off, pb_total) = panel_offsets(mk, taps, n, k);
    let mut pb = vec![0.0f32; pb_total];
    let pbp = SendPtr(pb.as_mut_ptr());
    let jobs: Vec<(usize, usize)> = taps
        .iter()
        .enumerate()
        .flat_map(|(ti, tp)| {
            let nr = tp.micro(mk, n).nr;
            (0..tp.cols(n).div_ceil(nr)).map(move |q| (ti, q))
        })
        .collect();
    jobs.par_iter().for_each(|&(ti, q)| {
        let tp = taps[ti];
        let nr = tp.micro(mk, n).nr;
        let cols = tp.cols(n);
        let (c0, c1) = (q * nr, ((q + 1) * nr).min(cols));
        // SAFETY: panel q of tap ti: k·nr floats at pb_off[ti] + q·k·nr, this job's.
        let dst = unsafe {
            std::slice::from_raw_parts_mut(pbp.get().add(pb_off[ti] + q * k * nr), k * nr)
        };
        fill(&tp, nr, (c0, c1), dst);
    });
    (pb, pb_off)
}

/// Columns `c0..c1` of a tap as runs along one output row each:
/// `f(column, image, oy, ox, len)`.
#[inline(always)]
fn for_each_run(
    tp: &Tap,
    (c0, c1): (usize, usize),
    mut f: impl FnMut(usize, usize, usize, usize, usize),
) {
    let (ry, rx) = (tp.y1 - tp.y0, tp.x1 - tp.x0);
    let mut c = c0;
    while c < c1 {
        let (img, r) = (c / (ry * rx), c % (ry * rx));
        let (oy, ox) = (tp.y0 + r / rx, tp.x0 + r % rx);
        let len = (tp.x1 - ox).min(c1 - c);
        f(c, img, oy, ox, len);
        c += len;
    }
}

/// The GEMM stage both passes share: tasks over blocks of the `rows` output channels (of the
/// pass), each summing, tap after tap, `W_tap[rows] · B_tap` into its own planes of `plane`
/// floats per image, then copying them out. `add(tap, img, yy, run, acc)` adds one run of a
/// tap's product (image `img`, the tap's valid row `yy`) into one channel's planes `acc`.
struct TapGemms<'a> {
    mk: &'a Micro,
    taps: &'a [Tap],
    n: usize,
    rows: usize,
    k: usize,
    pa: &'a [f32],
    pa_len: usize,
    pb: &'a [f32],
    pb_off: &'a [usize],
    plane: usize,
    kw: usize,
}

impl TapGemms<'_> {
    fn run(
        &self,
        min_tasks: usize,
        out: &mut [f32],
        add: impl Fn(&Tap, usize, usize, &[f32], &mut [f32]) + Sync,
    ) {
        let mr = self.mk.mr;
        let panels = self.rows.div_ceil(mr);
        let mbp = panels.div_ceil(min_tasks.max(1)).max(1);
        let per_row = self.n * self.plane;
        assert_eq!(out.len(), self.rows * per_row, "taps: output length");
        let op = SendPtr(out.as_mut_ptr());
        (0..panels.div_ceil(mbp)).into_par_iter().for_each_init(
            || (Vec::new(), Vec::new()),
            |(acc, tmp): &mut (Vec<f32>, Vec<f32>), mb| {
                let i0 = mb * mbp * mr;
                let rows = (mbp * mr).min(self.rows - i0);
                acc.clear();
                acc.resize(rows * per_row, 0.0);
                for (ti, tp) in self.taps.iter().enumerate() {
                    let cols = tp.cols(self.n);
                    tmp.resize(rows * cols, 0.0);
                    let t = tp.ky * self.kw + tp.kx;
                    tp.micro(self.mk, self.n).gemm_packed(
                        rows,
                        cols,
                        self.k,
                        &self.pa[t * self.pa_len + i0 * self.k..],
                        &self.pb[self.pb_off[ti]..],
                        tmp,
                        cols,
                        false,
                    );
                    let (ry, rx) = (tp.y1 - tp.y0, tp.x1 - tp.x0);
                    for r in 0..rows {
                        let src = &tmp[r * cols..][..cols];
                        let dst = &mut acc[r * per_row..][..per_row];
                        for (q, run) in src.chunks_exact(rx).enumerate() {
                            add(tp, q / ry, q % ry, run, dst);
                        }
                    }
                }
                for r in 0..rows {
                    for img in 0..self.n {
                        let src = &acc[r * per_row + img * self.plane..][..self.plane];
                        // SAFETY: plane (img, i0 + r) of the [n, rows, plane] output: inside
                        // it (length checked above), and this task's rows only.
                        unsafe {
                            std::ptr::copy_nonoverlapping(
                                src.as_ptr(),
                                op.get().add((img * self.rows + i0 + r) * self.plane),
                                self.plane,
                            )
                        };
                    }
                }
            },
        );
    }
}
