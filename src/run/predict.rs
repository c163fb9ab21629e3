//! `predict`: poses (and lie-full's Σ) of single images as JSON.

use super::error::Result;
use super::restore::restore;
use crate::data;
use crate::tensor::Tensor;
use std::path::{Path, PathBuf};

/// Each image's predicted pose (translation, quaternion \[w, x, y, z\], and for `lie-full` the 6×6
/// covariance in [ρ, φ] order) as JSON.
pub fn predict_json(checkpoint: &Path, images: &[PathBuf]) -> Result<serde_json::Value> {
    let mut r = restore(checkpoint)?;
    let out = images
        .iter()
        .map(|img| predict_one(&mut r, img))
        .collect::<Result<Vec<_>>>()?;
    Ok(serde_json::Value::Array(out))
}

/// [`predict_json`] on every frame of a split of `root` (any layout), each entry with its
/// scene, recording, frame and ground-truth pose.
pub fn predict_split_json(
    checkpoint: &Path,
    root: &Path,
    scenes: &[String],
    split: data::Split,
    layout: &data::Layout,
) -> Result<serde_json::Value> {
    let samples = data::load_split_with(root, scenes, split, layout)?;
    let mut r = restore(checkpoint)?;
    let mut out = Vec::with_capacity(samples.len());
    for s in &samples {
        let mut j = predict_one(&mut r, &s.image)?;
        j["scene"] = serde_json::json!(s.scene);
        j["recording"] = serde_json::json!(s.seq);
        j["frame"] = serde_json::json!(s.frame);
        j["true_translation"] = serde_json::json!(s.pose.t);
        j["true_quaternion_wxyz"] = serde_json::json!(s.pose.q);
        out.push(j);
    }
    Ok(serde_json::Value::Array(out))
}

/// One image's entry of [`predict_json`].
fn predict_one(r: &mut super::restore::Restored, img: &Path) -> Result<serde_json::Value> {
    let tcfg = crate::data::TransformConfig {
        resize: Some(r.cfg.size),
        ..Default::default()
    };
    {
        // The loader's decode + resize (JPEG DCT scaling included), so that predictions see
        // the pixels training saw.
        let rgb = data::transform::load_resized_with(img, tcfg.resize, tcfg.dct_scaling)?;
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let mut chw = vec![0.0f32; 3 * h * w];
        data::transform::normalize_into(&rgb, &mut chw);
        let (y, feat) = r
            .net
            .predict_with_features(Tensor::from_vec(&[1, 3, h, w], chw));
        let pose = r.loss.predict(y.data());
        let mut j = serde_json::json!({
            "image": img.display().to_string(),
            "translation": pose.t,
            "quaternion_wxyz": pose.q,
        });
        if let Some(c) = r.loss.covariance(y.data()) {
            // With a stored novelty term, Σ is the predictive one `eval --uncertainty` scores.
            // (Only with the calibration fitted on that Σ, or none.)
            let nov = r.novelty.as_ref().filter(|n| {
                r.calibration
                    .is_none_or(|c| c.with_novelty && c.with_neighbours == n.has_poses())
            });
            // `train --calibrate-folds` may have kept the image-novelty Σ in place of the
            // network's.
            let images = r
                .images
                .as_ref()
                .filter(|_| r.calibration.is_some_and(|c| c.with_image));
            let c = match (nov, images) {
                (_, Some(im)) => {
                    let eta = im.eta(&crate::uncertainty::descriptor(&rgb));
                    j["image_novelty"] = serde_json::json!(eta);
                    // With the neighbour term: the stored bank's M about the prediction.
                    let m = r
                        .novelty
                        .as_ref()
                        .filter(|_| r.calibration.is_some_and(|c| c.with_neighbours))
                        .and_then(|n| n.neighbour_moment(feat.data(), &pose))
                        .unwrap_or_else(nalgebra::Matrix6::zeros);
                    let s = im.sigma(eta) + m;
                    std::array::from_fn(|i| std::array::from_fn(|k| s[(i, k)]))
                }
                (Some(n), None) => {
                    let m = nalgebra::Matrix6::from_fn(|i, k| c[i][k]);
                    let terms = n.terms(feat.data(), &pose);
                    j["feature_novelty"] = serde_json::json!(terms.0);
                    // Where the training frames that look like this one were taken, about the
                    // prediction (the neighbour term's 1σ, uncalibrated): large for a frame
                    // that resembles views from elsewhere.
                    if let Some(mm) = &terms.1 {
                        let tr = |o: usize| {
                            (mm[(o, o)] + mm[(o + 1, o + 1)] + mm[(o + 2, o + 2)]).sqrt()
                        };
                        j["neighbour_spread_translation_m"] = serde_json::json!(tr(0));
                        j["neighbour_spread_rotation_deg"] = serde_json::json!(tr(3).to_degrees());
                    }
                    let s = n.add_terms(&m, terms);
                    std::array::from_fn(|i| std::array::from_fn(|k| s[(i, k)]))
                }
                (None, None) => c,
            };
            // A calibration of the image-novelty Σ scales no other Σ: without its bank, none.
            let cal = r.calibration.as_ref().filter(|c| {
                !c.with_image
                    || (r.images.is_some()
                        && (!c.with_neighbours
                            || r.novelty.as_ref().is_some_and(|n| n.has_poses())))
            });
            crate::uncertainty::describe_covariance(&mut j, &c, cal);
        }
        Ok(j)
    }
}
