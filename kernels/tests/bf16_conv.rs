//! The bf16 convolutions (the conv driver on the bf16 pair kernels): the portable forward
//! equals a naive bf16 convolution to the bit; the AVX512-BF16 kernel equals the portable one
//! to the bit in all three passes on ResNet34's layer kinds under several work splits; and
//! every pass stays within f32's summation bound of an f64 convolution of the bf16-rounded
//! inputs, while it really rounds (its error against the unrounded inputs is bf16's, not f32's).

use lieposenet_kernels::bf16::{self, bf16_to_f32, dp_pair, f32_to_bf16, Bf16Path};
use lieposenet_kernels::conv::{self, Tuning};
use lieposenet_kernels::testdata::{conv_inputs, conv_square, pixel_tile_rows};
use lieposenet_kernels::winograd;
use lieposenet_kernels::Conv2dGeom;

/// ResNet34's convolution kinds (stem, 3×3/1, 3×3/2, 1×1/2 per stage) on small planes, plus
/// odd shapes (3 → 5 channels, a 2×2/3 kernel, an odd K everywhere).
fn shapes() -> Vec<Conv2dGeom> {
    vec![
        conv_square(2, 3, (32, 43), 64, (7, 2, 3)),
        conv_square(1, 64, (16, 22), 64, (3, 1, 1)),
        conv_square(2, 64, (16, 22), 128, (3, 2, 1)),
        conv_square(2, 64, (16, 22), 128, (1, 2, 0)),
        conv_square(1, 128, (8, 11), 128, (3, 1, 1)),
        conv_square(1, 128, (8, 11), 256, (3, 2, 1)),
        conv_square(1, 256, (4, 6), 512, (3, 2, 1)),
        conv_square(1, 512, (2, 3), 512, (3, 1, 1)),
        conv_square(3, 3, (9, 7), 5, (3, 1, 1)),
        conv_square(2, 5, (11, 10), 9, (2, 3, 1)),
        conv_square(1, 7, (5, 5), 3, (1, 1, 0)),
    ]
}

/// Work splits: the default, one forcing many tiny blocks and chunks, one splitting the
/// weights' rows (`a_split`) and one summing backward-weight by pixel ranges.
fn tunings() -> Vec<Tuning> {
    let d = Tuning::default();
    vec![
        d,
        Tuning {
            col_budget: 1,
            min_tile_pixels: 1,
            min_tasks: 64,
            kb_min: 1,
            kb_max_blocks: 5,
            bw_target_tasks: 64,
            bw_chunk: 5,
            bw_private: 0,
            ..d
        },
        Tuning {
            a_split: 1,
            super_budget: 300,
            bw_private: 0,
            ..d
        },
        Tuning {
            bw_private: usize::MAX,
            bw_ranges: 3,
            bw_chunk: 7,
            ..d
        },
    ]
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn rounded(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| bf16_to_f32(f32_to_bf16(x))).collect()
}

/// Column `k = (c, ky, kx)` of output pixel `(img, oy, ox)`: the input value it multiplies.
fn col(g: &Conv2dGeom, x: &[f32], img: usize, k: usize, oy: usize, ox: usize) -> f32 {
    let (c, ky, kx) = (k / (g.kh * g.kw), k / g.kw % g.kh, k % g.kw);
    let iy = (oy * g.sh + ky) as isize - g.ph as isize;
    let ix = (ox * g.sw + kx) as isize - g.pw as isize;
    if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
        return 0.0;
    }
    x[((img * g.c_in + c) * g.h + iy as usize) * g.w + ix as usize]
}

/// The K order of the bf16 forward at output pixel `(oy, ox)`: `(c, ky, kx)` in turn, except
/// where the forward runs as an implicit GEMM (padding below the kernel), an odd channel
/// count padded at every tap:
/// - by columns (its virtual columns, in whole vectors of 16, times its channel pairs at every
///   tap, at most 15 % more than the pixels times the K pairs): over channel pairs, each pair
///   tap by tap;
/// - else by pixels (the pad at every tap and the output channels in blocks of 64 within
///   15 %): kernel row, channel pair, kernel column, from the first to the last kernel row
///   that reads the input for some output row of the pixel's tile (`pixel_tile_rows`).
///
/// `None` is a pad.
fn k_order(g: &Conv2dGeom, oy: usize, ox: usize) -> Vec<Option<usize>> {
    let khw = g.kh * g.kw;
    // The virtual row: one side's padding at stride 1, else the phases' width.
    let wq = match (g.sh, g.sw) {
        (1, 1) => g.w + g.pw.max(g.kw - 1 - g.pw),
        (_, sw) => g.out_w() + (g.kw - 1) / sw,
    };
    let virtual_cols = (g.out_h() * wq).div_ceil(16) * 16;
    // ... and an odd channel count's pad at every tap.
    let done = virtual_cols * g.c_in.div_ceil(2) * khw;
    let useful = g.out_h() * g.out_w() * (g.c_in * khw).div_ceil(2);
    // Or by pixels: the pad at every tap, and the output channels in blocks of 64, within 15 %.
    let pairs = g.c_in.div_ceil(2) * khw * 100 <= (g.c_in * khw).div_ceil(2) * 115;
    let by_pixels = pairs && g.c_out.div_ceil(64) * 64 * 100 <= g.c_out * 115;
    let pair =
        |cp: usize, t: usize| [2 * cp, 2 * cp + 1].map(|c| (c < g.c_in).then_some(c * khw + t));
    let implicit = g.ph < g.kh && g.pw < g.kw;
    if implicit && done * 100 <= useful * 115 {
        (0..g.c_in.div_ceil(2) * khw)
            .flat_map(|i| pair(i / khw, i % khw))
            .collect()
    } else if implicit && by_pixels {
        let rows = pixel_tile_rows(g, oy, ox);
        let reads = |ky: usize| {
            rows.iter()
                .any(|&y| (y * g.sh + ky) >= g.ph && (y * g.sh + ky) - g.ph < g.h)
        };
        let first = (0..g.kh)
            .find(|&ky| reads(ky))
            .expect("an output row reads the input");
        let last = (0..g.kh).rev().find(|&ky| reads(ky)).unwrap();
        (first..=last)
            .flat_map(|ky| {
                (0..g.c_in.div_ceil(2))
                    .flat_map(move |cp| (0..g.kw).map(move |kx| (cp, ky * g.kw + kx)))
            })
            .flat_map(|(cp, t)| pair(cp, t))
            .collect()
    } else {
        let kk = g.c_in * khw;
        (0..kk.div_ceil(2) * 2)
            .map(|k| (k < kk).then_some(k))
            .collect()
    }
}

/// The bf16 forward written out: per output, `vdpbf16ps` steps over K pairs in order from +0
/// ([`k_order`]), a pad being `+0 × −0`.
fn naive_forward(g: &Conv2dGeom, x: &[f32], w: &[f32]) -> Vec<f32> {
    let kk = g.c_in * g.kh * g.kw;
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut y = vec![0f32; g.y_len()];
    let bf = |v: f32| f32_to_bf16(v) as u32;
    for img in 0..g.n {
        for co in 0..g.c_out {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = 0f32;
                    for pair in k_order(g, oy, ox).chunks_exact(2) {
                        let av = |k: Option<usize>| k.map_or(0, |k| bf(w[co * kk + k]));
                        let bv =
                            |k: Option<usize>| k.map_or(0x8000, |k| bf(col(g, x, img, k, oy, ox)));
                        let a = av(pair[0]) << 16 | av(pair[1]);
                        let b = bv(pair[0]) << 16 | bv(pair[1]);
                        acc = dp_pair(acc, a, b);
                    }
                    y[((img * g.c_out + co) * oh + oy) * ow + ox] = acc;
                }
            }
        }
    }
    y
}

/// The three passes in f64 and their magnitudes Σ|a·b| (for the summation bound).
struct Exact {
    y: Vec<f64>,
    dx: Vec<f64>,
    dw: Vec<f64>,
    my: Vec<f64>,
    mdx: Vec<f64>,
    mdw: Vec<f64>,
}

fn exact(g: &Conv2dGeom, x: &[f32], w: &[f32], dy: &[f32]) -> Exact {
    let kk = g.c_in * g.kh * g.kw;
    let (oh, ow) = (g.out_h(), g.out_w());
    let z = |n| vec![0f64; n];
    let mut e = Exact {
        y: z(g.y_len()),
        dx: z(g.x_len()),
        dw: z(g.w_len()),
        my: z(g.y_len()),
        mdx: z(g.x_len()),
        mdw: z(g.w_len()),
    };
    for img in 0..g.n {
        for co in 0..g.c_out {
            for oy in 0..oh {
                for ox in 0..ow {
                    let yi = ((img * g.c_out + co) * oh + oy) * ow + ox;
                    let d = dy[yi] as f64;
                    for k in 0..kk {
                        let (c, ky, kx) = (k / (g.kh * g.kw), k / g.kw % g.kh, k % g.kw);
                        let iy = (oy * g.sh + ky) as isize - g.ph as isize;
                        let ix = (ox * g.sw + kx) as isize - g.pw as isize;
                        if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                            continue;
                        }
                        let xi = ((img * g.c_in + c) * g.h + iy as usize) * g.w + ix as usize;
                        let (xv, wv) = (x[xi] as f64, w[co * kk + k] as f64);
                        e.y[yi] += wv * xv;
                        e.my[yi] += (wv * xv).abs();
                        e.dx[xi] += wv * d;
                        e.mdx[xi] += (wv * d).abs();
                        e.dw[co * kk + k] += xv * d;
                        e.mdw[co * kk + k] += (xv * d).abs();
                    }
                }
            }
        }
    }
    e
}

/// `|got − want| ≤ (terms + 2)·2⁻²⁴·mag` elementwise: f32 summation's worst case.
fn within(what: &str, got: &[f32], want: &[f64], mag: &[f64], terms: usize) {
    let k = (terms as f64 + 2.0) * f32::EPSILON as f64;
    for (i, ((&g, &w), &m)) in got.iter().zip(want).zip(mag).enumerate() {
        let tol = k * m + 1e-30;
        assert!(
            (g as f64 - w).abs() <= tol,
            "{what}[{i}]: {g} against {w}, off by {:.3e} > {tol:.3e}",
            (g as f64 - w).abs()
        );
    }
}

/// Norm-wise relative error of `got` against `want`.
fn rel(got: &[f32], want: &[f64]) -> f64 {
    let num: f64 = got
        .iter()
        .zip(want)
        .map(|(&g, &w)| (g as f64 - w).powi(2))
        .sum();
    let den: f64 = want.iter().map(|w| w * w).sum();
    (num / den.max(1e-300)).sqrt()
}

type Passes = (Vec<f32>, Vec<f32>, Vec<f32>);

fn passes(path: Bf16Path, g: &Conv2dGeom, t: &Tuning, x: &[f32], w: &[f32], dy: &[f32]) -> Passes {
    let mk = bf16::micro_on(path);
    let (mut y, mut dx, mut dw) = (
        vec![0f32; g.y_len()],
        vec![0f32; g.x_len()],
        vec![0f32; g.w_len()],
    );
    conv::conv2d_forward_on(mk, g, t, x, w, None, &mut y);
    conv::conv2d_backward_data_on(mk, g, t, dy, w, &mut dx);
    conv::conv2d_backward_weight_on(mk, g, t, x, dy, &mut dw);
    (y, dx, dw)
}

#[test]
fn portable_forward_equals_naive_bf16_to_the_bit() {
    for g in shapes() {
        let [x, w, _] = conv_inputs(&g);
        let want = bits(&naive_forward(&g, &x, &w));
        // The forward's splits (pixels, rows) sum each output the same way; two suffice here
        // (all four run in the hardware comparison).
        for (ti, t) in tunings().iter().enumerate().step_by(2) {
            let mut y = vec![0f32; g.y_len()];
            conv::conv2d_forward_on(
                bf16::micro_on(Bf16Path::Portable),
                &g,
                t,
                &x,
                &w,
                None,
                &mut y,
            );
            assert!(
                bits(&y) == want,
                "{g:?}, tuning {ti}: portable bf16 forward differs from the naive one"
            );
        }
    }
}

#[test]
fn avx512bf16_equals_portable_to_the_bit() {
    if !Bf16Path::Avx512Bf16.supported() {
        eprintln!("no AVX512-BF16 on this CPU: only the portable path is checked");
        return;
    }
    for g in shapes() {
        let [x, w, dy] = conv_inputs(&g);
        for (ti, t) in tunings().iter().enumerate() {
            if ti == 1 && g.flops() > 3e6 {
                // One-column blocks multiply 47 padding columns per tile: the small shapes
                // cover those splits; on the large ones the emulation would take minutes.
                continue;
            }
            let p = passes(Bf16Path::Portable, &g, t, &x, &w, &dy);
            let h = passes(Bf16Path::Avx512Bf16, &g, t, &x, &w, &dy);
            assert!(bits(&p.0) == bits(&h.0), "{g:?}, tuning {ti}: forward");
            assert!(
                bits(&p.1) == bits(&h.1),
                "{g:?}, tuning {ti}: backward-data"
            );
            assert!(
                bits(&p.2) == bits(&h.2),
                "{g:?}, tuning {ti}: backward-weight"
            );
        }
    }
}

#[test]
fn every_pass_sums_the_rounded_inputs_within_f32_bounds_and_really_rounds() {
    let path = bf16::bf16_path();
    for g in shapes() {
        let [x, w, dy] = conv_inputs(&g);
        let (xr, wr, dyr) = (rounded(&x), rounded(&w), rounded(&dy));
        let e = exact(&g, &xr, &wr, &dyr);
        let exact_unrounded = exact(&g, &x, &w, &dy);
        let kk = g.c_in * g.kh * g.kw;
        let taps = g.kh.div_ceil(g.sh) * g.kw.div_ceil(g.sw);
        for (ti, t) in tunings().iter().enumerate() {
            let (y, dx, dw) = passes(path, &g, t, &x, &w, &dy);
            let what = |p: &str| format!("{g:?}, tuning {ti}, {p}");
            within(&what("forward"), &y, &e.y, &e.my, kk + 1);
            within(
                &what("backward-data"),
                &dx,
                &e.dx,
                &e.mdx,
                (g.c_out + 1) * taps + 8,
            );
            within(
                &what("backward-weight"),
                &dw,
                &e.dw,
                &e.mdw,
                g.n * g.out_h() * g.out_w() + 8,
            );
            // Against the unrounded inputs the error is bf16's (8 significant bits: ~1e-3
            // norm-wise on these sums), far above f32's ~1e-7: the inputs were rounded.
            for (p, got, want) in [
                ("forward", &y, &exact_unrounded.y),
                ("backward-data", &dx, &exact_unrounded.dx),
                ("backward-weight", &dw, &exact_unrounded.dw),
            ] {
                let r = rel(got, want);
                assert!(
                    (1e-4..2e-2).contains(&r),
                    "{}: relative error {r:.2e} is not bf16's",
                    what(p)
                );
            }
        }
    }
}

/// The bf16 Winograd forward and backward-data (only `benches/bf16_choice.rs` runs them):
/// their error against f64 is bf16's amplified by the transforms (measured 3.9e-3 for F2 and
/// 2.5e-2 for F4 against bf16 direct's 2.1e-3), prepared weights give the same bits, and the
/// two paths agree to the bit.
#[test]
fn bf16_winograd_is_bf16_accurate_and_bit_identical_across_paths() {
    use lieposenet_kernels::winograd::{Plan, Tile};
    let g = conv_square(2, 64, (8, 11), 64, (3, 1, 1));
    let [x, w, dy] = conv_inputs(&g);
    let e = exact(&g, &x, &w, &dy);
    let scale = vec![1.0f32; g.c_out];
    for (tile, bound) in [(Tile::F2, 8e-3), (Tile::F4, 5e-2)] {
        let run = |path: Bf16Path| {
            let p = Plan::new(bf16::micro_on(path), &g, tile);
            let (mut y, mut yp, mut dx) = (
                vec![0f32; g.y_len()],
                vec![0f32; g.y_len()],
                vec![0f32; g.x_len()],
            );
            p.forward(&x, &w, &mut y);
            p.forward_prepared(&p.prepare_forward_scaled(&w, &scale), &x, &mut yp);
            p.backward_data(&dy, &w, &mut dx);
            (y, yp, dx)
        };
        let (y, yp, dx) = run(Bf16Path::Portable);
        assert!(
            bits(&y) == bits(&yp),
            "{tile:?}: prepared weights change the bits"
        );
        let (ry, rdx) = (rel(&y, &e.y), rel(&dx, &e.dx));
        assert!(
            ry < bound && rdx < bound,
            "{tile:?}: errors {ry:.2e} / {rdx:.2e} over {bound:.0e}"
        );
        assert!(
            ry > 1e-4,
            "{tile:?}: error {ry:.2e} is f32's: nothing was rounded"
        );
        if Bf16Path::Avx512Bf16.supported() {
            let (hy, _, hdx) = run(Bf16Path::Avx512Bf16);
            assert!(
                bits(&hy) == bits(&y) && bits(&hdx) == bits(&dx),
                "{tile:?}: paths differ"
            );
        }
    }
}

/// The per-layer, per-pass choice of `--precision bf16` (the crate's dispatch under
/// `set_precision`): a 3×3 stride-1 forward (and its backward-data, run as a forward) runs
/// bf16 direct where that is modelled faster than its f32 tile (layer 1 at 64×85, layer 4's
/// 2×3 and 4×6 planes) and keeps f32 Winograd where not (layer 1 at 128×171 where its
/// transforms run on 16 tiles, layer 3 at 256×341); backward-data stays off
/// the flipped-kernel route where the weights outnumber the pixels (layer 4 at 64×85 and
/// 128×171), and backward-weight keeps f32 Winograd; strided 3×3 forwards take the bf16 kernel
/// however few their columns, 1×1 ones from 512. The dispatched forward and prepared
/// inference give the bf16 kernel's bits. (The only test of this binary that sets the
/// process-wide precision; the others name their kernels.)
#[test]
fn bf16_precision_chooses_per_layer_and_pass() {
    use lieposenet_kernels::{
        conv2d_forward, conv2d_forward_prepared, conv2d_forward_scaled, conv_algorithm,
        set_precision, Precision, PreparedConv,
    };
    let path = bf16::bf16_path();
    if bf16::available().is_err() {
        return;
    }
    set_precision(Precision::Bf16);
    let algos = |g: &Conv2dGeom| conv_algorithm(g);
    let l4_64 = conv_square(32, 512, (2, 3), 512, (3, 1, 1));
    let l4_128 = conv_square(32, 512, (4, 6), 512, (3, 1, 1));
    let l3_256 = conv_square(16, 256, (16, 22), 256, (3, 1, 1));
    let l1_128 = conv_square(32, 64, (32, 43), 64, (3, 1, 1));
    let l1_64 = conv_square(32, 64, (16, 22), 64, (3, 1, 1));
    let strided_b1 = conv_square(1, 256, (16, 22), 512, (3, 2, 1));
    let one_few = conv_square(32, 128, (8, 11), 256, (1, 2, 0));
    let one_fewer = conv_square(32, 256, (4, 6), 512, (1, 2, 0));
    let one_many = conv_square(32, 64, (32, 43), 128, (1, 2, 0));
    let got: Vec<String> = [
        &l4_64,
        &l4_128,
        &l3_256,
        &l1_128,
        &l1_64,
        &strided_b1,
        &one_few,
        &one_many,
        &one_fewer,
    ]
    .iter()
    .map(|g| algos(g))
    .collect();
    set_precision(Precision::Fp32);
    let l1_wide = winograd::modelled_terms(&l1_128, winograd::Pass::Forward, winograd::Tile::F4).1;
    let fwd = |a: &str| a.split(" / ").next().unwrap().to_string();
    let want = [
        "bf16 direct / direct / wino F2x3",
        // Backward-data as the forward of the flipped kernel from 1 pixel per channel.
        "bf16 direct / bf16 direct / wino F4x3",
        "wino F4 / wino F4 / wino F4",
        // f32 F4 where its transforms run on 16 tiles (the AVX-512 path), modelled (and
        // measured) faster than bf16 direct; on 8 tiles bf16 direct is modelled faster.
        // Backward-weight on 1,376 pixels a plane: the implicit GEMM over pixel pairs.
        if l1_wide {
            "wino F4 / wino F4 / bf16 implicit"
        } else {
            "bf16 direct / bf16 direct / bf16 implicit"
        },
        // Backward-data as the forward of the flipped kernel, modelled faster than F4.
        "bf16 direct / bf16 direct / wino F4",
        // 88 columns: below the backward passes' 512.
        "bf16 direct / direct / direct",
        "bf16 direct / bf16 direct / bf16 direct",
        "bf16 direct / bf16 direct / bf16 direct",
        // 192 columns: below 512.
        "direct / direct / direct",
    ];
    // The forward's choice holds on every f32 path but for layer 1 at 128×171 (which build
    // of the transforms runs decides it, above); the backward passes' tiles follow the
    // f32 kernel's shape (the strings are AVX-512's 8×48, as `LIEPOSENET_ISA=portable` gives
    // the 4×8 kernel other tiles).
    let fwds = |v: &[String]| v.iter().map(|a| fwd(a)).collect::<Vec<_>>();
    let want: Vec<String> = want.iter().map(|s| s.to_string()).collect();
    assert_eq!(fwds(&got), fwds(&want), "{got:?}");
    if lieposenet_kernels::micro::active() == lieposenet_kernels::micro::Isa::Avx512 {
        assert_eq!(got, want);
    }
    // Same bits as the bf16 kernel named directly, trained and prepared: a stride-1 layer
    // (the implicit GEMM) and a strided one (pair panels).
    for g in [
        conv_square(2, 32, (16, 22), 48, (3, 1, 1)),
        conv_square(4, 64, (4, 6), 96, (3, 2, 1)),
    ] {
        let [x, w, _] = conv_inputs(&g);
        let scale: Vec<f32> = (0..g.c_out).map(|i| 0.5 + (i % 7) as f32 * 0.25).collect();
        let mk = bf16::micro_on(path);
        let t = Tuning::default();
        let (mut want, mut want_s) = (vec![0f32; g.y_len()], vec![0f32; g.y_len()]);
        conv::conv2d_forward_on(mk, &g, &t, &x, &w, None, &mut want);
        conv::conv2d_forward_on(mk, &g, &t, &x, &w, Some(&scale), &mut want_s);
        set_precision(Precision::Bf16);
        let a = fwd(&algos(&g));
        let (mut y, mut ys, mut yp) = (
            vec![0f32; g.y_len()],
            vec![0f32; g.y_len()],
            vec![0f32; g.y_len()],
        );
        conv2d_forward(&g, &x, &w, &mut y);
        conv2d_forward_scaled(&g, &x, &w, &scale, &mut ys);
        let p = PreparedConv::new(&g, &w, &scale);
        conv2d_forward_prepared(&g, &p, &x, &mut yp);
        set_precision(Precision::Fp32);
        assert_eq!(a, "bf16 direct", "{g:?}");
        assert_eq!(bits(&y), bits(&want), "dispatched forward");
        assert_eq!(bits(&ys), bits(&want_s), "dispatched scaled forward");
        assert_eq!(bits(&yp), bits(&want_s), "prepared inference");
    }
}

/// Shapes the implicit backward-weight runs (stride 1, output channels in 64s): ResNet34's
/// 3×3 stride-1 layers on small planes (two images and five, so one range and four), and odd
/// ones (5 input channels, so a short tile; a 2×2 kernel with padding 1; a 1×1; a 1×1 plane).
fn implicit_bw_shapes() -> Vec<Conv2dGeom> {
    vec![
        conv_square(2, 64, (16, 22), 64, (3, 1, 1)),
        conv_square(5, 64, (7, 9), 64, (3, 1, 1)),
        conv_square(1, 128, (8, 11), 128, (3, 1, 1)),
        conv_square(2, 512, (2, 3), 512, (3, 1, 1)),
        conv_square(3, 5, (5, 7), 64, (2, 1, 1)),
        conv_square(2, 32, (6, 5), 128, (1, 1, 0)),
        conv_square(3, 64, (1, 1), 64, (3, 1, 1)),
    ]
}

#[test]
fn implicit_backward_weight_is_bf16_exact_and_the_same_bits_on_every_path_and_thread_count() {
    let path = bf16::bf16_path();
    for g in implicit_bw_shapes() {
        let mk = bf16::micro_on(path);
        assert!(conv::backward_weight_implicit_applies(&g, mk), "{g:?}");
        let [x, _, dy] = conv_inputs(&g);
        let run = |path: Bf16Path| {
            let mut dw = vec![0f32; g.w_len()];
            conv::conv2d_backward_weight_implicit(bf16::micro_on(path), &g, &x, &dy, &mut dw);
            dw
        };
        let dw = run(path);
        // Within f32's summation bound of the rounded inputs' exact sums: each element is one
        // chain per range over its images' pixel pairs (zeros for the columns past a row).
        let w = vec![0f32; g.w_len()];
        let e = exact(&g, &rounded(&x), &w, &rounded(&dy));
        let chain = g.n * g.out_h() * (g.w + g.pw.max(g.kw - 1 - g.pw)) + 2;
        within(
            &format!("{g:?} implicit backward-weight"),
            &dw,
            &e.dw,
            &e.mdw,
            chain + 8,
        );
        let r = rel(&dw, &exact(&g, &x, &w, &dy).dw);
        assert!(
            (1e-4..2e-2).contains(&r),
            "{g:?}: relative error {r:.2e} is not bf16's"
        );
        // The f32-packed bf16 route sums in another order, with the same rounded inputs.
        let mut dw_panels = vec![0f32; g.w_len()];
        conv::conv2d_backward_weight_on(mk, &g, &Tuning::default(), &x, &dy, &mut dw_panels);
        within(
            &format!("{g:?} panels"),
            &dw_panels,
            &e.dw,
            &e.mdw,
            chain + 8,
        );
        // One thread: the same bits (the ranges are the geometry's, not the pool's).
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        assert!(
            bits(&one.install(|| run(path))) == bits(&dw),
            "{g:?}: thread count"
        );
        if path == Bf16Path::Avx512Bf16 && g.flops() < 2e8 {
            assert!(
                bits(&run(Bf16Path::Portable)) == bits(&dw),
                "{g:?}: paths differ"
            );
        }
    }
}
