//! Why `--precision bf16` keeps f32 Winograd on the 3×3 stride-1 layers: per ResNet34 3×3/1
//! layer (128×171 input), the forward's error against an f64 convolution (batch 2) and its
//! time (batch 32, median of 7) for bf16 direct convolution, bf16 Winograd F2 and F4 (the
//! transformed tiles and weights rounded to bf16 before the GEMMs) and f32 Winograd F2 and F4.
//!
//!     cargo bench -p lieposenet-kernels --bench bf16_choice
use lieposenet_kernels::bf16;
use lieposenet_kernels::conv::{self, Tuning};
use lieposenet_kernels::micro::Micro;
use lieposenet_kernels::testdata::{conv_inputs, conv_square, RESNET34_3X3_128X171};
use lieposenet_kernels::winograd::{Plan, Tile};
use lieposenet_kernels::Conv2dGeom;
use std::time::Instant;

/// One way to run a layer's forward into `y`.
type Run<'a> = Box<dyn FnMut(&mut [f32]) + 'a>;

/// The 3×3, padding-1 convolution in f64.
fn exact(g: &Conv2dGeom, x: &[f32], w: &[f32]) -> Vec<f64> {
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut y = vec![0f64; g.y_len()];
    for img in 0..g.n {
        for co in 0..g.c_out {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut s = 0f64;
                    for c in 0..g.c_in {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (iy, ix) = ((oy + ky) as isize - 1, (ox + kx) as isize - 1);
                                if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                    continue;
                                }
                                let xi =
                                    ((img * g.c_in + c) * g.h + iy as usize) * g.w + ix as usize;
                                s += w[(co * g.c_in + c) * 9 + ky * 3 + kx] as f64 * x[xi] as f64;
                            }
                        }
                    }
                    y[((img * g.c_out + co) * oh + oy) * ow + ox] = s;
                }
            }
        }
    }
    y
}

fn rel(a: &[f32], b: &[f64]) -> f64 {
    let n: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y).powi(2)).sum();
    (n / b.iter().map(|y| y * y).sum::<f64>()).sqrt()
}

fn median_ms(f: &mut dyn FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..7)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[3]
}

fn main() {
    lieposenet_kernels::memory::tune_allocator();
    let (bm, fm) = (bf16::micro(), Micro::active());
    println!(
        "bf16 path {}, f32 path {}; relative RMS error against f64 (batch 2) | ms at batch 32",
        bf16::bf16_path().name(),
        fm.isa.name()
    );
    println!();
    println!("| layer | bf16 direct | bf16 F2 | bf16 F4 | f32 F2 | f32 F4 |");
    println!("|---|---|---|---|---|---|");
    let t = Tuning::default();
    for &(c, h, w) in &RESNET34_3X3_128X171 {
        let mut cells = Vec::new();
        for (n, timed) in [(2, false), (32, true)] {
            let g = conv_square(n, c, (h, w), c, (3, 1, 1));
            let [x, wt, _] = conv_inputs(&g);
            let e = (!timed).then(|| exact(&g, &x, &wt));
            let mut y = vec![0f32; g.y_len()];
            let mut runs: Vec<Run> = vec![
                Box::new(|y| conv::conv2d_forward_on(bm, &g, &t, &x, &wt, None, y)),
                Box::new(|y| Plan::new(bm, &g, Tile::F2).forward(&x, &wt, y)),
                Box::new(|y| Plan::new(bm, &g, Tile::F4).forward(&x, &wt, y)),
                Box::new(|y| Plan::new(fm, &g, Tile::F2).forward(&x, &wt, y)),
                Box::new(|y| Plan::new(fm, &g, Tile::F4).forward(&x, &wt, y)),
            ];
            for (i, r) in runs.iter_mut().enumerate() {
                match &e {
                    Some(e) => {
                        r(&mut y);
                        cells.push(format!("{:.1e}", rel(&y, e)));
                    }
                    None => {
                        let ms = median_ms(&mut || r(&mut y));
                        cells[i] += &format!(" / {ms:.2} ms");
                    }
                }
            }
        }
        println!("| 3×3/1 {c}→{c} at {h}×{w} | {} |", cells.join(" | "));
    }
}
