//! Winograd F(2×2,3×3), F(4×4,3×3), F(2×3,3×3) and F(4×3,3×3), all three passes, against an f64 direct-convolution
//! oracle: every ResNet34 3×3 stride-1 channel count (small planes), random shapes (proptest),
//! edge tiles, every microkernel path this CPU runs, and bitwise determinism across thread
//! counts.
//!
//! Error measure: for each output element, `|got - exact| / mag`, where `mag` is the sum of
//! `|w|·|x|` (forward), `|w|·|dy|` (backward-data) or `|x|·|dy|` (backward-weight) over the
//! products behind it, and `exact` the f64 sum. Direct f32 summation of `K` products is bounded
//! by `(K + 2) ε` in this measure. Winograd adds the rounding of the transforms, amplified by
//! the size of the transform matrices' entries, and those errors come from the whole α × α
//! patch of a tile, not only from the output's own products. So the tolerance is
//! `KAPPA[tile] · (K + 16) · ε · (mag + mean(mag) / 4)` (see [`KAPPA_F2`], [`KAPPA_F4`]): the
//! `+ 16` and the mean term cover transform rounding where K or an output's own products are
//! small. An indexing bug gives errors of order `mag` itself, 10⁴–10⁷ times these bounds.
//!
//! That bound grows with Σ|w||x|, ~√K times an output on signed data, so at c_in = 512 F4's
//! admits errors of half the output's RMS. Each tensor is therefore also held to an RMS and a
//! max bound relative to its exact RMS, `A · ε · √(K + 16)`, with `A` per tile calibrated from
//! measurement ([`per_tensor_bounds`]); `bound_rejects_one_dropped_channel` shows that it
//! rejects one dropped input channel of 512 in every pass, on every tile.

mod common;

use common::Rng;
use lieposenet_kernels::micro::{available, Micro};
use lieposenet_kernels::testdata::{conv3x3 as geom, RESNET34_3X3_128X171, RESNET34_3X3_64X85};
use lieposenet_kernels::winograd::{self, Tile};
use lieposenet_kernels::Conv2dGeom;
use proptest::prelude::*;

/// F(2×2,3×3): its matrices hold only 0, ±1, ±½; an output is a signed sum of 16 products
/// whose transforms add at most 4 × 4 terms, so its rounding is a small multiple of direct's.
const KAPPA_F2: f64 = 2.0;
/// F(4×4,3×3): Bᵀ and Aᵀ hold entries up to 5 and 8 and G fractions down to 1/24; the input and
/// output transforms mix values of very different size, and measured errors (see
/// `resnet34_shapes`, printed with --nocapture) reach a few times F2's.
const KAPPA_F4: f64 = 16.0;
/// F(2×3,3×3): F(3,3) along columns holds entries up to 3 (Bᵀ) and 4 (Aᵀ) and G fractions
/// down to 1/6, between F2 and F4. F(4×3,3×3) takes F4's bound (its rows are F4's).
const KAPPA_F3: f64 = 8.0;

/// Per-tensor bounds `(RMS, max)` on the error, in units of `ε·√(K + 16)·rms(exact)`, per tile.
///
/// Model: a tensor's relative error is the transforms' rounding, amplified by the tile's
/// matrices (a constant per tile, independent of K), plus the f32 accumulation of K products,
/// which grows like √K relative to the output; `√(K + 16)` covers both. The element-wise bound
/// above scales with `Σ|w||x|` per output, ~√K times the output's RMS on signed data, so at
/// c_in = 512 it admits errors of the output's own size; this one does not.
///
/// Calibration (AVX-512, AVX2 and portable kernels; every fixed case here plus 3000 random
/// shapes): the worst RMS was 0.35 (F2), 0.79 (F2x3), 1.66 (F4), 1.41 (F4x3); the worst max
/// 1.8, 4.2, 38 and 17 (the max of a few-element tensor is noisy; at c_in = 512 it is ≤ 17).
/// The bounds are ~3× those. Dropping one of 512 input channels gives an RMS error of
/// `rms/√512`, ~5400 units here (`bound_rejects_one_dropped_channel`).
fn per_tensor_bounds(t: Tile) -> (f64, f64) {
    match t {
        Tile::F2 => (1.0, 6.0),
        Tile::F2x3 => (2.5, 14.0),
        Tile::F4 | Tile::F4x3 => (5.0, 120.0),
    }
}

fn kappa(t: Tile) -> f64 {
    match t {
        Tile::F2 => KAPPA_F2,
        Tile::F4 | Tile::F4x3 => KAPPA_F4,
        Tile::F2x3 => KAPPA_F3,
    }
}

/// Exact (f64) forward, backward-data and backward-weight, each with its `mag`.
struct Oracle {
    y: Vec<f64>,
    y_mag: Vec<f64>,
    dx: Vec<f64>,
    dx_mag: Vec<f64>,
    dw: Vec<f64>,
    dw_mag: Vec<f64>,
}

/// One loop over every product `x[b,ci,iy,ix] · w[co,ci,ky,kx]` of the convolution, feeding
/// all three passes (innermost loop along output columns).
fn oracle(g: &Conv2dGeom, x: &[f32], w: &[f32], dy: &[f32]) -> Oracle {
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut o = Oracle {
        y: vec![0.0; g.y_len()],
        y_mag: vec![0.0; g.y_len()],
        dx: vec![0.0; g.x_len()],
        dx_mag: vec![0.0; g.x_len()],
        dw: vec![0.0; g.w_len()],
        dw_mag: vec![0.0; g.w_len()],
    };
    for b in 0..g.n {
        for co in 0..g.c_out {
            for ci in 0..g.c_in {
                for ky in 0..3 {
                    for kx in 0..3 {
                        let wi = ((co * g.c_in + ci) * 3 + ky) * 3 + kx;
                        let wv = w[wi] as f64;
                        let (mut s, mut sm) = (0.0, 0.0);
                        for oy in 0..oh {
                            let iy = (oy + ky) as isize - g.ph as isize;
                            if iy < 0 || iy as usize >= g.h {
                                continue;
                            }
                            for ox in 0..ow {
                                let ix = (ox + kx) as isize - g.pw as isize;
                                if ix < 0 || ix as usize >= g.w {
                                    continue;
                                }
                                let xi =
                                    ((b * g.c_in + ci) * g.h + iy as usize) * g.w + ix as usize;
                                let yi = ((b * g.c_out + co) * oh + oy) * ow + ox;
                                let (xv, dv) = (x[xi] as f64, dy[yi] as f64);
                                o.y[yi] += wv * xv;
                                o.y_mag[yi] += (wv * xv).abs();
                                o.dx[xi] += wv * dv;
                                o.dx_mag[xi] += (wv * dv).abs();
                                s += xv * dv;
                                sm += (xv * dv).abs();
                            }
                        }
                        o.dw[wi] += s;
                        o.dw_mag[wi] += sm;
                    }
                }
            }
        }
    }
    o
}

/// Largest `|got - want| / (mag · ε)` and largest `|got - want| / ((mag + mean(mag)/4) · ε)`.
fn max_err(got: &[f32], want: &[f64], mag: &[f64]) -> (f64, f64) {
    assert_eq!(got.len(), want.len());
    let floor = mag.iter().sum::<f64>() / mag.len().max(1) as f64 / 4.0;
    let eps = f32::EPSILON as f64;
    let (mut own, mut tol) = (0.0f64, 0.0f64);
    for ((&g, &w), &m) in got.iter().zip(want).zip(mag) {
        let e = (g as f64 - w).abs();
        assert!(e.is_finite(), "non-finite output {g} (want {w})");
        if m > 0.0 {
            own = own.max(e / (m * eps));
        }
        if m + floor > 0.0 {
            tol = tol.max(e / ((m + floor) * eps));
        } else {
            assert!(e == 0.0, "output {g} where every product is zero");
        }
    }
    (own, tol)
}

/// Per-tensor error relative to the exact tensor's RMS, in units of `ε·√(K + 16)`:
/// (RMS error, largest error). An all-zero exact tensor must be matched exactly. The RMS is
/// floored at the magnitudes' RMS over `√K` (about the RMS of a sum of K signed products
/// that do not cancel): a tensor of a few outputs whose sums cancel (one input pixel, one
/// channel: a single output) would otherwise be held to its own small size. On any tensor
/// of more than a few outputs the floor is below its RMS and changes nothing.
fn rms_err(got: &[f32], want: &[f64], mag: &[f64], terms: usize) -> (f64, f64) {
    let n = want.len().max(1) as f64;
    let rms = |v: &[f64]| (v.iter().map(|w| w * w).sum::<f64>() / n).sqrt();
    let scale = rms(want).max(rms(mag) / (terms.max(1) as f64).sqrt());
    let (mut sq, mut big) = (0.0f64, 0.0f64);
    for (&g, &w) in got.iter().zip(want) {
        let e = (g as f64 - w).abs();
        sq += e * e;
        big = big.max(e);
    }
    if scale == 0.0 {
        assert!(big == 0.0, "non-zero output where the exact tensor is zero");
        return (0.0, 0.0);
    }
    let unit = scale * f32::EPSILON as f64 * (terms as f64 + 16.0).sqrt();
    ((sq / n).sqrt() / unit, big / unit)
}

/// One pass's errors: the element-wise measures of [`max_err`] and the per-tensor ones of
/// [`rms_err`].
#[derive(Clone, Copy, Debug)]
struct PassErr {
    own: f64,
    tol: f64,
    rms: f64,
    max: f64,
}

fn pass_err(got: &[f32], want: &[f64], mag: &[f64], terms: usize) -> PassErr {
    let (own, tol) = max_err(got, want, mag);
    let (rms, max) = rms_err(got, want, mag, terms);
    PassErr { own, tol, rms, max }
}

/// Per pass: its errors and K, the products behind each output.
struct Errors {
    fwd: PassErr,
    bwd_data: PassErr,
    bwd_weight: PassErr,
}

/// One test case: a geometry, inputs drawn from a seed and their exact results. The oracle
/// costs far more than the Winograd passes, so each case computes it once for every
/// microkernel and tile that runs on it.
struct Case {
    g: Conv2dGeom,
    x: Vec<f32>,
    w: Vec<f32>,
    dy: Vec<f32>,
    o: Oracle,
}

impl Case {
    fn new(g: &Conv2dGeom, seed: u64) -> Case {
        let mut r = Rng::new(seed);
        let (x, w, dy) = (r.vec(g.x_len()), r.vec(g.w_len()), r.vec(g.y_len()));
        let o = oracle(g, &x, &w, &dy);
        Case { g: *g, x, w, dy, o }
    }
}

/// Products behind one output of forward, backward-data and backward-weight.
fn terms(g: &Conv2dGeom) -> [usize; 3] {
    [g.c_in * 9, g.c_out * 9, g.n * g.out_h() * g.out_w()]
}

/// Runs the three passes with `micro` and measures them against `o` (the case's own oracle,
/// or a deliberately wrong one in `bound_rejects_one_dropped_channel`).
fn run_against(micro: &Micro, case: &Case, o: &Oracle, t: Tile) -> Errors {
    let Case { g, x, w, dy, .. } = case;
    let mut y = vec![f32::NAN; g.y_len()]; // must be overwritten
    let mut dx = vec![f32::NAN; g.x_len()];
    let mut dw = vec![f32::NAN; g.w_len()];
    let plan = winograd::Plan::new(micro, g, t);
    plan.forward(x, w, &mut y);
    plan.backward_data(dy, w, &mut dx);
    plan.backward_weight(x, dy, &mut dw);
    let [kf, kd, kw] = terms(g);
    Errors {
        fwd: pass_err(&y, &o.y, &o.y_mag, kf),
        bwd_data: pass_err(&dx, &o.dx, &o.dx_mag, kd),
        bwd_weight: pass_err(&dw, &o.dw, &o.dw_mag, kw),
    }
}

/// The three passes' names, errors and K.
fn passes(g: &Conv2dGeom, e: &Errors) -> [(&'static str, PassErr, usize); 3] {
    let [kf, kd, kw] = terms(g);
    [
        ("forward", e.fwd, kf),
        ("backward-data", e.bwd_data, kd),
        ("backward-weight", e.bwd_weight, kw),
    ]
}

/// Every bound one pass must meet: the element-wise `KAPPA · (K + 16)` in units of
/// ε·(mag + mean(mag)/4), and the per-tensor [`per_tensor_bounds`]. `Err` names the first broken.
fn pass_verdict(t: Tile, err: PassErr, k: usize) -> Result<(), String> {
    let (rms_lim, max_lim) = per_tensor_bounds(t);
    let broken = [
        ("element-wise", err.tol, kappa(t) * (k as f64 + 16.0)),
        ("RMS", err.rms, rms_lim),
        ("max/RMS", err.max, max_lim),
    ];
    match broken.into_iter().find(|&(_, v, l)| v > l) {
        Some((how, v, l)) => Err(format!("{how} error {v:.3} > {l:.3}")),
        None => Ok(()),
    }
}

fn verdict(g: &Conv2dGeom, t: Tile, e: &Errors) -> Result<(), String> {
    for (what, err, k) in passes(g, e) {
        pass_verdict(t, err, k).map_err(|m| format!("{what} {g:?} {t:?}: {m}"))?;
    }
    Ok(())
}

/// Asserts every bound of [`verdict`].
fn check(micro: &Micro, case: &Case, t: Tile) -> Errors {
    let e = run_against(micro, case, &case.o, t);
    if let Err(msg) = verdict(&case.g, t, &e) {
        panic!("{msg}");
    }
    e
}

/// Every ResNet34 3×3 stride-1 channel count on small planes (odd sizes, so edge tiles occur),
/// both tiles, every microkernel path. Prints the measured errors.
#[test]
fn resnet34_shapes() {
    let shapes = [
        geom(2, 64, (11, 13), 64, (1, 1)),
        geom(2, 128, (9, 10), 128, (1, 1)),
        geom(2, 256, (8, 11), 256, (1, 1)),
        geom(2, 512, (4, 6), 512, (1, 1)),
    ];
    let cases: Vec<Case> = shapes
        .iter()
        .map(|g| Case::new(g, 7 + g.c_in as u64))
        .collect();
    for isa in available() {
        let micro = Micro::for_isa(isa);
        for case in &cases {
            let g = &case.g;
            for t in Tile::ALL {
                let e = check(micro, case, t);
                let [kf, kd, kw] = terms(g);
                println!(
                    "{:>8} c={:<3} {:>2}x{:<2} {:?}: max err / (mag·eps): fwd {:6.2} (K={kf}), \
                     bwd-data {:6.2} (K={kd}), bwd-weight {:6.2} (K={kw}); per tensor / \
                     (rms·eps·sqrt(K+16)), RMS and max: fwd {:.3} {:.3}, bwd-data {:.3} {:.3}, \
                     bwd-weight {:.3} {:.3}",
                    isa.name(),
                    g.c_in,
                    g.h,
                    g.w,
                    t,
                    e.fwd.own,
                    e.bwd_data.own,
                    e.bwd_weight.own,
                    e.fwd.rms,
                    e.fwd.max,
                    e.bwd_data.rms,
                    e.bwd_data.max,
                    e.bwd_weight.rms,
                    e.bwd_weight.max,
                );
            }
        }
    }
}

/// The bound's power, without touching the kernels: the real passes measured against an oracle
/// that drops input channel 137 of 512 (x and w zeroed there, so the oracle's forward misses
/// that channel's products, its backward-data that channel's dx, its backward-weight those
/// dw) must be rejected, in every pass and on every tile, and the per-tensor RMS bound alone
/// must reject each by over 100×: on F4, F2x3 and F4x3 the element-wise bound (printed)
/// admits the forward.
#[test]
fn bound_rejects_one_dropped_channel() {
    let g = geom(2, 512, (4, 6), 512, (1, 1));
    let case = Case::new(&g, 7 + 512);
    let drop = 137;
    let (mut x, mut w) = (case.x.clone(), case.w.clone());
    let plane = g.h * g.w;
    for b in 0..g.n {
        x[(b * g.c_in + drop) * plane..][..plane].fill(0.0);
    }
    for co in 0..g.c_out {
        w[(co * g.c_in + drop) * 9..][..9].fill(0.0);
    }
    let wrong = oracle(&g, &x, &w, &case.dy);
    let micro = Micro::active();
    for t in Tile::ALL {
        let e = run_against(micro, &case, &wrong, t);
        for (what, err, k) in passes(&g, &e) {
            let v = pass_verdict(t, err, k);
            println!("{t:?} {what} against the dropped-channel oracle: {err:?} -> {v:?}");
            assert!(
                v.is_err(),
                "{t:?} {what}: a dropped channel passes ({err:?})"
            );
            let (rms_lim, _) = per_tensor_bounds(t);
            assert!(err.rms > 100.0 * rms_lim, "{t:?} {what}: margin {err:?}");
        }
    }
}

/// Runs `f` on a fresh pool of `n` worker threads.
fn on_threads<R: Send>(n: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build()
        .unwrap()
        .install(f)
}

/// Backward-weight's three schemes: more tiles than one chunk holds with a dU too large to
/// keep per task (the chunked path), one chunk (tasks over groups of c_out panels: 10 panels
/// in groups of 4, 4, 2; and 37 channels, whose last group is one partial panel) and many
/// tiles on few channels (per-range dUs); each within tolerance of the oracle and
/// bit-identical for 1, 2 and 3 threads, on every tile.
#[test]
fn backward_weight_schemes() {
    let micro = Micro::active();
    for g in [
        geom(2, 128, (26, 40), 128, (1, 1)),
        geom(2, 96, (4, 6), 80, (1, 1)),
        geom(2, 40, (4, 6), 37, (1, 1)),
        geom(8, 8, (30, 31), 16, (1, 1)),
    ] {
        let mut r = Rng::new(5);
        let (x, dy) = (r.vec(g.x_len()), r.vec(g.y_len()));
        let case = Case::new(&g, 11);
        for t in Tile::ALL {
            check(micro, &case, t);
            let runs: Vec<Vec<u32>> = [1, 2, 3]
                .iter()
                .map(|&n| {
                    let mut dw = vec![0.0; g.w_len()];
                    on_threads(n, || winograd::backward_weight(&g, t, &x, &dy, &mut dw));
                    dw.iter().map(|v| v.to_bits()).collect()
                })
                .collect();
            assert!(runs[0] == runs[1] && runs[0] == runs[2], "{t:?} {g:?}");
        }
    }
}

/// Paddings 0, 1, 2 in each direction, planes smaller than, equal to and one past a tile.
#[test]
fn paddings_and_edge_tiles() {
    let mut cases = Vec::new();
    for ph in 0..=2 {
        for pw in 0..=2 {
            for (h, w) in [(1, 1), (3, 3), (4, 5), (6, 7), (7, 9), (10, 3)] {
                if h + 2 * ph < 3 || w + 2 * pw < 3 {
                    continue;
                }
                let g = geom(2, 5, (h, w), 3, (ph, pw));
                cases.push(Case::new(&g, (h * 31 + w * 7 + ph * 3 + pw) as u64));
            }
        }
    }
    for isa in available() {
        let micro = Micro::for_isa(isa);
        for case in &cases {
            for t in Tile::ALL {
                check(micro, case, t);
            }
        }
    }
}

/// Bit-identical results for 1, 2 and 3 worker threads, on shapes with many tile blocks,
/// several c_out blocks and several backward-weight chunks.
#[test]
fn thread_count_determinism() {
    let shapes = [
        geom(3, 24, (23, 29), 40, (1, 1)),
        geom(1, 64, (5, 6), 200, (1, 1)),
        geom(4, 9, (17, 19), 7, (2, 0)),
    ];
    for g in &shapes {
        let mut r = Rng::new(99);
        let (x, w, dy) = (r.vec(g.x_len()), r.vec(g.w_len()), r.vec(g.y_len()));
        for t in Tile::ALL {
            let outs: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = [1, 2, 3]
                .iter()
                .map(|&n| {
                    on_threads(n, || {
                        let mut y = vec![0.0; g.y_len()];
                        let mut dx = vec![0.0; g.x_len()];
                        let mut dw = vec![0.0; g.w_len()];
                        winograd::forward(g, t, &x, &w, &mut y);
                        winograd::backward_data(g, t, &dy, &w, &mut dx);
                        winograd::backward_weight(g, t, &x, &dy, &mut dw);
                        (y, dx, dw)
                    })
                })
                .collect();
            for o in &outs[1..] {
                let same =
                    |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits());
                assert!(same(&o.0, &outs[0].0), "forward {g:?} {t:?}");
                assert!(same(&o.1, &outs[0].1), "backward-data {g:?} {t:?}");
                assert!(same(&o.2, &outs[0].2), "backward-weight {g:?} {t:?}");
            }
        }
    }
}

#[test]
fn supports_only_3x3_stride1_small_padding() {
    let g = geom(1, 2, (5, 5), 2, (1, 1));
    assert!(winograd::supports(&g));
    assert!(!winograd::supports(&Conv2dGeom { sh: 2, ..g }));
    assert!(!winograd::supports(&Conv2dGeom { kw: 5, ..g }));
    assert!(!winograd::supports(&Conv2dGeom { ph: 3, ..g }));
    assert!(!winograd::supports(&Conv2dGeom { h: 1, ph: 0, ..g }));
}

fn any_geom() -> impl Strategy<Value = Conv2dGeom> {
    (
        (1..=3usize, 1..=20usize, 1..=20usize),
        (1..=14usize, 1..=14usize),
        (0..=2usize, 0..=2usize),
    )
        .prop_map(|((n, ci, co), (h, w), (ph, pw))| {
            geom(
                n,
                ci,
                (h.max(3 - 2 * ph.min(1)), w.max(3 - 2 * pw.min(1))),
                co,
                (ph, pw),
            )
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    /// Random shapes, every tile, all passes, every microkernel path, within tolerance.
    #[test]
    fn random_shapes_match_oracle(g in any_geom(), ti in 0..Tile::ALL.len(), seed in any::<u64>()) {
        let t = Tile::ALL[ti];
        let case = Case::new(&g, seed);
        for isa in available() {
            check(Micro::for_isa(isa), &case, t);
        }
    }
}

/// The cached `U` / `dU` buffer holds stale values from a larger earlier layer: a small layer
/// after a large one must still be exact to tolerance (and never read past its own data).
#[test]
fn small_layer_after_large_layer() {
    let micro = Micro::active();
    let big = geom(1, 96, (6, 7), 80, (1, 1));
    let small = geom(2, 5, (5, 6), 3, (1, 1));
    let cases = [
        Case::new(&big, 1),
        Case::new(&small, 2),
        Case::new(&big, 3),
        Case::new(&small, 4),
    ];
    for t in Tile::ALL {
        for case in &cases {
            check(micro, case, t);
        }
    }
}

/// `choose`: Winograd for the ResNet34 3×3/1 layers at batch 32 (both bench inputs) except
/// layer 4's 2×3 plane (direct there, but for backward-weight's one-tile F2x3), direct for
/// layer 4 at batch 1 (the weight transform outweighs the convolution), and `None` for
/// geometries Winograd does not handle.
#[test]
fn choose_follows_the_cost_model() {
    use lieposenet_kernels::winograd::{choose, Pass};
    let passes = [Pass::Forward, Pass::BackwardData, Pass::BackwardWeight];
    let (big, small) = (RESNET34_3X3_128X171, RESNET34_3X3_64X85);
    // Layer 4 at 64×85 (its 2×3 plane) is checked on its own below.
    for (c, h, w) in big.into_iter().chain(small[..3].iter().copied()) {
        let g = geom(32, c, (h, w), c, (1, 1));
        for p in passes {
            let t = choose(&g, p);
            println!("{c}ch {h}x{w} batch 32 {p:?}: {t:?}");
            assert!(t.is_some(), "{g:?} {p:?}");
        }
    }
    for (n, h, w) in [(1, 2, 3), (1, 4, 6)] {
        let g = geom(n, 512, (h, w), 512, (1, 1));
        for p in passes {
            assert_eq!(choose(&g, p), None, "{g:?} {p:?}");
        }
    }
    // Layer 4 at 64×85: direct or the one-tile F2x3 (on the AVX-512 kernel the transformed
    // weights outweigh the GEMM savings on 32 tiles in forward and backward-data; measured
    // on the AVX2 kernel, F2x3 was fastest in all three passes). Never a square tile, which
    // would compute a third more outputs than the plane has.
    let g = geom(32, 512, (2, 3), 512, (1, 1));
    for p in passes.into_iter().chain([Pass::Inference]) {
        let t = choose(&g, p);
        println!("512ch 2x3 batch 32 {p:?}: {t:?}");
        assert!(matches!(t, None | Some(Tile::F2x3)), "{p:?}: {t:?}");
    }
    // Inference (weights transformed once) takes Winograd wherever the forward does.
    for (c, h, w) in small.into_iter().chain([big[3]]) {
        let g = geom(32, c, (h, w), c, (1, 1));
        let t = choose(&g, Pass::Inference);
        println!("{c}ch {h}x{w} batch 32 Inference: {t:?}");
        if choose(&g, Pass::Forward).is_some() {
            assert!(t.is_some(), "{g:?}");
        }
    }
    // Inference keeps each layer's U for the whole run: on the 4×6 and 2×3 planes (layers 3–4,
    // the large weights) at most 2.5× the weights (F2 or F2x3, never F4x3 or F4), while F4 on
    // layer 3's 8×11 plane, modelled 1.5–1.8× the bounded tiles' speed, stays where the
    // forward takes it.
    for (c, h, w) in [(256, 4, 6), (512, 4, 6), (512, 2, 3)] {
        let t = choose(&geom(32, c, (h, w), c, (1, 1)), Pass::Inference);
        assert!(
            matches!(t, Some(Tile::F2 | Tile::F2x3)),
            "{c}ch {h}x{w}: {t:?}"
        );
    }
    let g = geom(32, 256, (8, 11), 256, (1, 1));
    if choose(&g, Pass::Forward) == Some(Tile::F4) {
        assert_eq!(choose(&g, Pass::Inference), Some(Tile::F4));
    }
    let g = geom(32, 64, (32, 43), 64, (1, 1));
    assert_eq!(choose(&Conv2dGeom { sh: 2, ..g }, Pass::Forward), None);
    assert_eq!(
        choose(
            &Conv2dGeom {
                kh: 1,
                kw: 1,
                ph: 0,
                pw: 0,
                ..g
            },
            Pass::Forward
        ),
        None
    );
}

/// The scaled forward (inference's folded batch-norm) gives exactly the bits of the plain
/// forward on pre-scaled weights: on every Winograd tile, every microkernel path, and through
/// the public entry on whatever path inference's choice and the policy pick (direct
/// included), with channel counts that are not multiples of the tile shape.
#[test]
fn scaled_forward_equals_forward_on_scaled_weights() {
    let mut rng = Rng::new(77);
    for (c_in, hw, c_out) in [(3, (5, 7), 5), (16, (9, 6), 13), (64, (8, 11), 64)] {
        let g = geom(2, c_in, hw, c_out, (1, 1));
        let x = rng.vec(g.x_len());
        let w = rng.vec(g.w_len());
        let scale: Vec<f32> = (0..c_out).map(|i| 0.25 + 0.1 * i as f32).collect();
        let ws: Vec<f32> = w
            .iter()
            .enumerate()
            .map(|(i, &v)| v * scale[i / (c_in * 9)])
            .collect();
        for isa in available() {
            let micro = Micro::for_isa(isa);
            for t in Tile::ALL {
                let mut a = vec![0.0; g.y_len()];
                let mut b = vec![f32::NAN; g.y_len()];
                let plan = winograd::Plan::new(micro, &g, t);
                plan.forward(&x, &ws, &mut a);
                plan.forward_scaled(&x, &w, &scale, &mut b);
                let same = a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits());
                assert!(same, "{isa:?} {t:?} {g:?}: scaled forward differs");
            }
        }
        // The direct driver (used where Winograd does not pay), and the public entry.
        let mut a = vec![0.0; g.y_len()];
        let mut b = vec![f32::NAN; g.y_len()];
        lieposenet_kernels::conv::conv2d_forward(&g, &x, &ws, &mut a);
        lieposenet_kernels::conv::conv2d_forward_scaled(&g, &x, &w, &scale, &mut b);
        let same = a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits());
        assert!(same, "direct {g:?}: scaled forward differs");
        // The public entry runs inference's choice (weights prepared once), on any policy.
        use lieposenet_kernels::WinogradPolicy;
        let tile = match lieposenet_kernels::winograd_policy() {
            WinogradPolicy::Auto => winograd::choose(&g, winograd::Pass::Inference),
            WinogradPolicy::Off => None,
            WinogradPolicy::F2 => Some(Tile::F2),
            WinogradPolicy::F4 => Some(Tile::F4),
        };
        match tile {
            Some(t) => winograd::forward(&g, t, &x, &ws, &mut a),
            None => lieposenet_kernels::conv::conv2d_forward(&g, &x, &ws, &mut a),
        }
        lieposenet_kernels::conv2d_forward_scaled(&g, &x, &w, &scale, &mut b);
        let same = a.iter().zip(&b).all(|(p, q)| p.to_bits() == q.to_bits());
        assert!(
            same,
            "public entry {g:?} ({tile:?}): scaled forward differs"
        );
    }
}
