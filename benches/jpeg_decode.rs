//! JPEG decode + `Resize(size)` per frame, one thread: `load_resized_with` with DCT-domain scaling,
//! and without (the full decode), with how far apart the two outputs are. One JSON line per
//! frame; `benches/jpeg_vs_pil.sh` runs it beside Pillow + torchvision.
//!
//! Run: `cargo bench --bench jpeg_decode -- [--reps N] [--size S] FRAME.jpg...`

use std::path::PathBuf;
use std::time::Instant;

use lieposenet::data::transform::load_resized_with;

/// Median of `reps` timed calls (ms), after one warm-up call.
fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[reps / 2]
}

fn main() {
    let mut args = std::env::args().skip(1).filter(|a| a != "--bench");
    let (mut reps, mut size, mut frames) = (15usize, 256usize, Vec::<PathBuf>::new());
    while let Some(a) = args.next() {
        match a.as_str() {
            "--reps" => reps = args.next().and_then(|v| v.parse().ok()).expect("--reps N"),
            "--size" => size = args.next().and_then(|v| v.parse().ok()).expect("--size S"),
            _ => frames.push(a.into()),
        }
    }
    for p in &frames {
        let scaled = load_resized_with(p, Some(size), true).expect("decodes");
        let full = load_resized_with(p, Some(size), false).expect("decodes");
        assert_eq!(scaled.dimensions(), full.dimensions());
        let (mut max, mut sum) = (0u8, 0u64);
        for (a, b) in scaled.as_raw().iter().zip(full.as_raw()) {
            max = max.max(a.abs_diff(*b));
            sum += a.abs_diff(*b) as u64;
        }
        let mean = sum as f64 / scaled.as_raw().len() as f64;
        let t_scaled = median_ms(reps, || {
            std::hint::black_box(load_resized_with(p, Some(size), true).unwrap());
        });
        let t_full = median_ms(reps, || {
            std::hint::black_box(load_resized_with(p, Some(size), false).unwrap());
        });
        println!(
            "{{\"frame\": {:?}, \"out\": [{}, {}], \"scaled_ms\": {t_scaled:.3}, \
             \"full_ms\": {t_full:.3}, \"max_diff\": {max}, \"mean_diff\": {mean:.4}}}",
            p.display().to_string(),
            scaled.width(),
            scaled.height()
        );
    }
}
