//! The image-novelty Σ: thumbnails, η's scale between recordings, the stored bank, and its
//! choice on left-out folds when held-out errors grow with η.

use crate::uncertainty_folds::{folds, Normal};
use image::{Rgb, RgbImage};
use lieposenet::io::Checkpoint;
use lieposenet::uncertainty::folds::{choose, image_frames};
use lieposenet::uncertainty::image::{image_sigma, ETA_FLOOR, IMAGE_GRID};
use lieposenet::uncertainty::{descriptor, FoldScores, FoldSigma, ImageNovelty};
use nalgebra::{Matrix6, Vector6};

/// An 85 × 64 image: a bright disc at (cx, cy) on a horizontal ramp, grey levels scaled by `k`
/// and offset by `o`.
fn picture(cx: f64, cy: f64, k: f64, o: f64) -> RgbImage {
    RgbImage::from_fn(85, 64, |x, y| {
        let (dx, dy) = (f64::from(x) - cx, f64::from(y) - cy);
        let v = 0.5 * f64::from(x)
            + if dx * dx + dy * dy < 100.0 {
                120.0
            } else {
                0.0
            };
        let g = (k * v + o).round().clamp(0.0, 255.0) as u8;
        Rgb([g, g, g])
    })
}

fn dist(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from(x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

#[test]
fn thumbnails_are_standardised_and_ignore_exposure_not_content() {
    let (gw, gh) = IMAGE_GRID;
    let a = descriptor(&picture(30.0, 30.0, 1.0, 10.0));
    assert_eq!(a.len(), gw * gh);
    let mean = a.iter().map(|&v| f64::from(v)).sum::<f64>() / a.len() as f64;
    let var = a
        .iter()
        .map(|&v| (f64::from(v) - mean).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    assert!(
        mean.abs() < 1e-6 && (var - 1.0).abs() < 1e-5,
        "{mean} {var}"
    );
    // Half again the contrast and another exposure: the same thumbnail, up to the rounding of
    // the pixels to whole grey levels.
    let b = descriptor(&picture(30.0, 30.0, 1.5, 3.0));
    assert!(dist(&a, &b) < 0.05, "{}", dist(&a, &b));
    // A shift of two pixels moves it far less than moving the disc across the frame.
    let near = descriptor(&picture(32.0, 30.0, 1.0, 10.0));
    let far = descriptor(&picture(65.0, 40.0, 1.0, 10.0));
    assert!(
        dist(&a, &near) * 4.0 < dist(&a, &far),
        "{} {}",
        dist(&a, &near),
        dist(&a, &far)
    );
    // The ramp runs left to right: the first column is darkest in every row of a disc-free part.
    let ramp = descriptor(&RgbImage::from_fn(64, 48, |x, _| Rgb([(x * 3) as u8; 3])));
    for row in ramp.chunks(gw) {
        assert!(row.windows(2).all(|w| w[0] < w[1]), "{row:?}");
    }
    // A flat image has no structure: all zeros, not NaN. Odd sizes still give the grid.
    assert!(descriptor(&RgbImage::from_pixel(40, 40, Rgb([7, 7, 7])))
        .iter()
        .all(|&v| v == 0.0));
    assert_eq!(descriptor(&picture(3.0, 3.0, 1.0, 0.0)).len(), gw * gh);
    assert_eq!(
        descriptor(&RgbImage::from_pixel(5, 3, Rgb([1, 2, 3]))).len(),
        gw * gh
    );
}

/// Three recordings of four identical thumbnails each, at 0, 3 and 10 along the first cell.
fn bank_rows() -> (Vec<Vec<f32>>, Vec<(String, u32)>) {
    let cells = IMAGE_GRID.0 * IMAGE_GRID.1;
    let at = |x: f32| {
        let mut v = vec![0.0f32; cells];
        v[0] = x;
        v
    };
    let thumbs = [0.0, 3.0, 10.0]
        .iter()
        .flat_map(|&x| std::iter::repeat_n(at(x), 4))
        .collect();
    let recs = (1..=3)
        .flat_map(|q| std::iter::repeat_n(("s".to_string(), q), 4))
        .collect();
    (thumbs, recs)
}

#[test]
fn eta_is_scaled_between_recordings_and_sigma_grows_as_its_power() {
    let (thumbs, recs) = bank_rows();
    let n = ImageNovelty::fit_on_bank(&thumbs, &recs).unwrap();
    // To the nearest other recording: 3, 3 and 7; the median is 3 (within a recording, 0).
    assert_eq!(n.meta.scale, 3.0);
    let mut q = thumbs[0].clone();
    q[0] = -6.0;
    assert!((n.eta(&q) - 2.0).abs() < 1e-12);
    // Σ = D(η) C D(η): each block scaled by η^{p/2} on either side.
    let c = Matrix6::from_fn(|i, j| if i == j { 1.0 + i as f64 } else { 0.1 });
    let n = n.with_sigma((2.0, 1.0), &c);
    let s = n.sigma(2.0);
    assert!((s[(0, 0)] - 4.0).abs() < 1e-12);
    assert!((s[(5, 5)] - 2.0 * 6.0).abs() < 1e-12);
    assert!((s[(0, 5)] - 2.0 * 2f64.sqrt() * 0.1).abs() < 1e-12);
    // A frame identical to a bank frame still gets a positive-definite Σ (η floored).
    assert_eq!(n.eta(&thumbs[5]), 0.0);
    assert_eq!(n.sigma(0.0), image_sigma(ETA_FLOOR, (2.0, 1.0), &c));
    assert!(n.sigma(0.0).cholesky().is_some());
    // One recording has no other to measure against; a thumbnail of the wrong size is refused.
    let e = ImageNovelty::fit_on_bank(&thumbs[..4], &recs[..4]).unwrap_err();
    assert!(e.to_string().contains("at least two recordings"), "{e}");
    let e = ImageNovelty::fit_on_bank(&[vec![0.0; 3]], &recs[..1]).unwrap_err();
    assert!(e.to_string().contains("48-cell thumbnail"), "{e}");
}

#[test]
fn the_stored_bank_loads_back_and_a_damaged_one_is_refused() {
    let (thumbs, recs) = bank_rows();
    let c = Matrix6::<f64>::identity() * 0.02;
    let n = ImageNovelty::fit_on_bank(&thumbs, &recs)
        .unwrap()
        .with_sigma((1.5, 0.5), &c);
    let mut ck = Checkpoint::default();
    assert_eq!(ImageNovelty::load(&ck).unwrap(), None);
    n.store(&mut ck).unwrap();
    n.store(&mut ck).unwrap();
    assert_eq!(ck.novelty.len(), 1, "stored once, replaced the second time");
    assert_eq!(ImageNovelty::load(&ck).unwrap(), Some(n.clone()));
    let key = "uncertainty_image_novelty";
    let good = ck.extra[key].clone();
    for (bad, says) in [
        (
            good.replace("\"scale\":3.0", "\"scale\":-1.0"),
            "not finite",
        ),
        (good.replace("[8,6]", "[4,12]"), "this build makes (8, 6)"),
        (good.replace("0.02", "-0.02"), "not positive definite"),
        ("{".to_string(), "invalid `uncertainty_image_novelty`"),
    ] {
        assert_ne!(bad, good);
        ck.extra.insert(key.into(), bad);
        let e = ImageNovelty::load(&ck).unwrap_err();
        assert!(e.to_string().contains(says), "{e}");
    }
    ck.extra.insert(key.into(), good);
    ImageNovelty::remove(&mut ck);
    assert!(ck.novelty.is_empty() && !ck.extra.contains_key(key));
}

/// Three folds of `n` frames whose η is uniform in [0.2, 3] and δ = η·sd·g, g standard
/// normal, divided by √(w/ν) with w ~ χ²_ν when `tail` is ν (a Student-t of ν dof with scale
/// matrix η²·diag(sd²)); the network's Σ and ν say nothing about it.
fn eta_folds(n: usize, seed: u64, sd: [f64; 6], tail: Option<usize>) -> Vec<FoldScores> {
    let mut f = folds(n, 1.0, 0.0, seed);
    let mut g = Normal(seed ^ 0x5eed);
    for fold in &mut f {
        fold.eta = fold
            .frames
            .iter_mut()
            .map(|fr| {
                let eta = 0.2 + 2.8 * g.uniform();
                let k = tail.map_or(1.0, |nu| {
                    let w: f64 = (0..nu).map(|_| g.next().powi(2)).sum();
                    (w / nu as f64).sqrt()
                });
                fr.delta = Vector6::from_fn(|i, _| eta * sd[i] * g.next() / k);
                eta
            })
            .collect();
    }
    f
}

/// C's diagonal within `tol` (relative) of sd².
fn assert_c(cm: &Matrix6<f64>, sd: [f64; 6], tol: f64) {
    for i in 0..6 {
        let want = sd[i] * sd[i];
        assert!(
            (cm[(i, i)] / want - 1.0).abs() < tol,
            "C[{i}] {} vs {want}",
            cm[(i, i)]
        );
    }
}

#[test]
fn the_image_sigma_is_kept_when_held_out_errors_grow_with_eta() {
    // δ ~ N(0, η²·C) with C = diag(0.01, 0.01, 0.01, 0.0025, 0.0025, 0.0025).
    let sd = [0.1, 0.1, 0.1, 0.05, 0.05, 0.05];
    let f = eta_folds(400, 5, sd, None);
    let ch = choose(&f).unwrap();
    assert_eq!(ch.sigma, FoldSigma::Image, "{:?}", ch.candidates);
    let c = ch.calibration;
    assert!(c.with_image && !c.with_novelty && c.novelty_weights.is_none());
    assert_eq!(FoldSigma::of(&c), FoldSigma::Image);
    // Fifteen candidates: network and novelty × four tails, and the image Σ Gaussian or with
    // each t's C fitted either way; the image Σ's NLL stored last.
    assert_eq!(ch.candidates.len(), 15);
    assert_eq!(ch.candidates.iter().filter(|k| k.c_tail).count(), 3);
    let [net, _, nb, img, img_m] = c.fold_nll.unwrap();
    assert!(
        nb.is_none() && img_m.is_none() && img.unwrap() < net.unwrap() - 0.3,
        "{:?}",
        ch.candidates
    );
    // The exponents and C the held-out errors imply: spread ∝ η in both blocks.
    let ((pr, pp), cm) = ch.image.unwrap();
    assert_eq!((pr, pp), (2.0, 2.0));
    assert_c(&cm, sd, 0.1);
    // Gaussian errors: the scales stay near one whatever the tail.
    if c.dof.is_none() {
        assert!((c.scale_rho - 1.0).abs() < 0.05 && (c.scale_phi - 1.0).abs() < 0.05);
    }
    // `image_frames` is the Σ the choice scored: D(η) C D(η), the network's Σ dropped.
    let fr = image_frames(&f[0], (pr, pp), &cm, false);
    let e = f[0].eta[0];
    assert!((fr[0].sigma[(1, 1)] - e * e * cm[(1, 1)]).abs() < 1e-15);
    // η unrelated to the errors: the image Σ is not kept.
    let mut f = folds(400, 2.0, 0.0, 11);
    let mut g = Normal(3);
    for fold in &mut f {
        fold.eta = fold
            .frames
            .iter()
            .map(|_| 0.2 + 2.8 * g.uniform())
            .collect();
    }
    let ch = choose(&f).unwrap();
    assert_ne!(ch.sigma, FoldSigma::Image, "{:?}", ch.candidates);
    assert!(ch.image.is_none() && !ch.calibration.with_image);
    // One η per frame or none.
    f[1].eta.pop();
    let e = choose(&f).unwrap_err();
    assert!(e.to_string().contains("one image novelty per frame"), "{e}");
}

#[test]
fn under_a_heavy_tail_the_image_sigma_is_fitted_as_the_t_scale_matrix() {
    // δ = η·sd·g / √(w/4), g standard normal, w ~ χ²₄: a Student-t of 4 dof with scale
    // matrix η²·diag(sd²). A Gaussian C would come out twice as wide (the t's variance).
    let sd = [0.2, 0.1, 0.1, 0.05, 0.05, 0.02];
    let f = eta_folds(500, 8, sd, Some(4));
    let ch = choose(&f).unwrap();
    assert_eq!(ch.sigma, FoldSigma::Image, "{:?}", ch.candidates);
    assert_eq!(ch.calibration.dof, Some(4.0), "{:?}", ch.candidates);
    let ((pr, pp), cm) = ch.image.unwrap();
    assert_eq!((pr, pp), (2.0, 2.0));
    // C is the t's scale matrix, and the calibration on top of it has nothing left to scale.
    assert_c(&cm, sd, 0.12);
    let c = ch.calibration;
    assert!(
        (c.scale_rho - 1.0).abs() < 0.02 && (c.scale_phi - 1.0).abs() < 0.02,
        "{c:?}"
    );
}

#[test]
fn the_image_sigma_with_the_neighbour_term_is_kept_when_errors_hold_both() {
    // δ ~ N(0, η²·C + λM): M of each frame its own (a spread of look-alike poses, up to
    // 0.4 m and 0.2 rad), of which the errors show a quarter.
    let sd = [0.1, 0.1, 0.1, 0.05, 0.05, 0.05];
    let lambda = 0.25;
    let mut f = eta_folds(500, 9, sd, None);
    let mut g = Normal(17);
    for fold in &mut f {
        fold.m =
            fold.frames
                .iter_mut()
                .zip(&fold.eta)
                .map(|(fr, &eta)| {
                    let (a, b) = (0.4 * g.uniform(), 0.2 * g.uniform());
                    let m = Matrix6::from_diagonal(&Vector6::from_fn(|i, _| {
                        if i < 3 {
                            a * a
                        } else {
                            b * b
                        }
                    }));
                    let s = Vector6::from_fn(|i, _| {
                        (eta * eta * sd[i] * sd[i] + lambda * m[(i, i)]).sqrt()
                    });
                    fr.delta = Vector6::from_fn(|i, _| s[i] * g.next());
                    m
                })
                .collect();
    }
    let ch = choose(&f).unwrap();
    assert_eq!(ch.sigma, FoldSigma::ImageNeighbours, "{:?}", ch.candidates);
    let c = ch.calibration;
    assert!(c.with_image && c.with_neighbours && !c.with_novelty);
    assert_eq!(FoldSigma::of(&c), FoldSigma::ImageNeighbours);
    let [_, _, nb, img, img_m] = c.fold_nll.unwrap();
    assert!(img_m.unwrap() < img.unwrap() - 0.05, "{:?}", ch.candidates);
    assert!(img_m.unwrap() < nb.unwrap() - 0.05, "{:?}", ch.candidates);
    // Stored as D (C/λ) D + M with the scales carrying λ: their product gives back η²·C.
    let ((pr, pp), cm) = ch.image.unwrap();
    assert_eq!((pr, pp), (2.0, 2.0));
    if c.dof.is_none() {
        let scaled: [f64; 6] =
            std::array::from_fn(|i| sd[i] / (if i < 3 { c.scale_rho } else { c.scale_phi }).sqrt());
        assert_c(&cm, scaled, 0.15);
        for s in [c.scale_rho, c.scale_phi] {
            assert!((s / lambda - 1.0).abs() < 0.15, "{c:?}");
        }
    }
    // The Σ the choice scored: D(η) C D(η) + M.
    let fr = image_frames(&f[0], (pr, pp), &cm, true);
    let e = f[0].eta[0].max(lieposenet::uncertainty::image::ETA_FLOOR);
    let want = e * e * cm[(3, 3)] + f[0].m[0][(3, 3)];
    assert!((fr[0].sigma[(3, 3)] - want).abs() < 1e-15);
}
