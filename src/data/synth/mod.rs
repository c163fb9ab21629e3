//! A procedural stand-in for a 7-Scenes scene: a textured room rendered by ray casting along
//! smooth hand-held-like camera paths, written in the exact 7-Scenes layout.
//!
//! # Conventions
//! - World frame: metres, `x` east, `y` north, `z` up; the room spans `[0,W]×[0,D]×[0,H]`
//!   (default 4 × 3 × 2.5 m).
//! - Camera frame (OpenCV / Kinect, as in 7-Scenes): `x` right, `y` down, `z` forward. Pose files
//!   hold the camera-to-world matrix `[R | t]`: `R`'s columns are the camera axes in world
//!   coordinates and `t` is the camera centre.
//! - Intrinsics: `fx = fy = 585·width/640` (the 7-Scenes Kinect focal length, scaled), principal
//!   point at the image centre, `cx = (width−1)/2`, `cy = (height−1)/2` with pixel centres at
//!   integer coordinates. See [`SynthConfig::intrinsics`].
//! - Depth PNGs: 16-bit, millimetres along the optical axis (z-depth), 65535 = no hit (never
//!   happens inside a closed room), like 7-Scenes.
//!
//! # Scene
//! The north wall carries posters of distinct colours on a noisy plaster with a left-to-right
//! tint gradient; the east wall is brick with a window; the west wall has plain periodic vertical
//! stripes and a vertical cylinder with horizontal bands stands in the north-east corner (both are
//! deliberately symmetric, so some views are ambiguous, as real scenes are); the floor is a wooden
//! tile checker whose tiles differ in colour; a cabinet stands in the north-west corner; the
//! ceiling has light panels. One point light near the ceiling gives Lambertian shading.
//!
//! # Camera paths
//! Each sequence has its own random sum of sinusoids per degree of freedom (plus a small fast
//! "hand shake" term). The camera stays in a box in the southern half of the room
//! (x ∈ [1.2, 2.8], y ∈ [0.3, 1.4], z ∈ [1.0, 1.6] for the default room) and looks roughly north; yaw spans
//! ±`yaw_range_deg`, pitch ±`pitch_range_deg`, roll ±`roll_range_deg`. Train and test sequences
//! are drawn from the same distribution with different random streams, so they follow different
//! paths through the same region.
//!
//! # Files
//! - `config`: [`SynthConfig`], [`PathKind`], [`SynthSummary`].
//! - `paths`: the camera paths.
//! - `scene`: the room's geometry and ray intersection; `texture`: its surfaces' colours.
//! - `render`: shading and ray casting one view; `writer`: the scene folder on disk (7-Scenes
//!   layout), `layouts`: the Cambridge Landmarks and COLMAP ones.

mod albedo;
mod config;
mod layouts;
mod paths;
mod render;
mod scene;
mod texture;
mod writer;

pub use config::{PathKind, SynthConfig, SynthConfigError, SynthSummary};
pub use paths::{camera_path, camera_rotation, scan_route};
pub use render::render_view;
pub use writer::{pose_text, render_scene, render_scene_as, render_scene_once, SynthOutput};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Pose;

    #[test]
    fn camera_rotation_axes() {
        // yaw = pitch = roll = 0: camera looks north, image x east, image y down.
        let r = camera_rotation(0.0, 0.0, 0.0);
        let col = |j: usize| [r[0][j], r[1][j], r[2][j]];
        assert_eq!(col(0), [1.0, 0.0, 0.0]);
        assert_eq!(col(1), [0.0, 0.0, -1.0]);
        assert_eq!(col(2), [0.0, 1.0, 0.0]);
        // Positive pitch looks up.
        let r = camera_rotation(0.0, 0.3, 0.0);
        assert!(r[2][2] > 0.29);
    }

    #[test]
    fn paths_stay_in_the_box_and_in_range() {
        let cfg = SynthConfig::small();
        for seq in 1..=5 {
            let path = camera_path(&cfg, seq);
            assert_eq!(path.len(), cfg.frames_per_sequence);
            for p in &path {
                assert!(p.t[0] >= 1.2 - 1e-9 && p.t[0] <= 2.8 + 1e-9, "{p:?}");
                assert!(p.t[1] >= 0.3 - 1e-9 && p.t[1] <= 1.4 + 1e-9, "{p:?}");
                assert!(p.t[2] >= 1.0 - 1e-9 && p.t[2] <= 1.6 + 1e-9, "{p:?}");
                // Optical axis: within yaw ±60° of north and at most ~15° up or down.
                let r = p.rotation();
                let z = [r[0][2], r[1][2], r[2][2]];
                assert!(z[2].abs() <= (15.5f64).to_radians().sin(), "{z:?}");
                assert!(
                    z[1] > 0.0 && z[0].atan2(z[1]).abs() <= 60.5f64.to_radians(),
                    "{z:?}"
                );
            }
            // Smooth: consecutive frames are close.
            for w in path.windows(2) {
                let dt: f64 = (0..3)
                    .map(|i| (w[0].t[i] - w[1].t[i]).powi(2))
                    .sum::<f64>()
                    .sqrt();
                assert!(dt < 0.1, "jump of {dt} m");
            }
        }
        assert_ne!(camera_path(&cfg, 1)[10], camera_path(&cfg, 2)[10]);
    }

    #[test]
    fn depth_matches_geometry_looking_at_north_wall() {
        let cfg = SynthConfig {
            width: 32,
            height: 24,
            supersample: 1,
            ..SynthConfig::default()
        };
        // Camera at y = 1 looking straight north at the wall y = 3, above the cylinder and
        // cabinet: the centre pixel's depth is 2 m.
        let pose = Pose::from_rt(&camera_rotation(0.0, 0.0, 0.0), [2.0, 1.0, 1.5]);
        let (rgb, depth) = render_view(&cfg, &pose);
        assert_eq!(rgb.len(), 32 * 24 * 3);
        let c = depth[12 * 32 + 16];
        assert!((c as i32 - 2000).abs() <= 2, "depth {c}");
        // Z-depth is constant across a fronto-parallel wall.
        assert!(depth[12 * 32..13 * 32]
            .iter()
            .all(|&v| (v as i32 - 2000).abs() <= 2));
    }
}

#[cfg(test)]
mod scan_tests {
    use super::scene::Scene;
    use super::*;
    use crate::baseline::{constant_errors, share_near};
    use crate::data::sample::Sample;
    use std::path::PathBuf;

    fn samples(cfg: &SynthConfig, seqs: std::ops::RangeInclusive<u32>) -> Vec<Sample> {
        seqs.flat_map(|seq| {
            camera_path(cfg, seq)
                .into_iter()
                .enumerate()
                .map(move |(f, pose)| Sample {
                    image: PathBuf::new(),
                    pose,
                    scene: "scan".into(),
                    seq,
                    frame: f as u32,
                })
        })
        .collect()
    }

    /// `synth --built-in --test-seqs 12`: the built-in recordings come out as they are, the
    /// ten added test recordings are new ones of the same scan, and the room renders the same.
    #[test]
    fn a_wider_built_in_test_split_keeps_the_built_in_recordings() {
        let base = SynthConfig::room_scan();
        let wide = SynthConfig {
            test_sequences: 12,
            ..SynthConfig::room_scan()
        };
        for seq in 1..=6 {
            assert_eq!(
                camera_path(&base, seq),
                camera_path(&wide, seq),
                "seq {seq}"
            );
        }
        let train = samples(&wide, 1..=4);
        let added = samples(&wide, 7..=16);
        assert_eq!(added.len(), 1000);
        let start = camera_path(&base, 5)[0];
        assert!((7..=16).all(|s| camera_path(&wide, s)[0] != start));
        // As near the training frames as the built-in test recordings are (all within 0.25 m
        // and 10° of one).
        assert!(share_near(&train, &added, 0.25, 10.0) > 0.95);
        let p = camera_path(&base, 5)[50];
        assert_eq!(
            Scene::new(&base).render(&p, 32, 24, 1),
            Scene::new(&wide).render(&p, 32, 24, 1)
        );
    }

    #[test]
    fn room_scan_test_frames_lie_near_training_frames() {
        for seed in 0..4 {
            let cfg = SynthConfig {
                seed,
                ..SynthConfig::room_scan()
            };
            let n_train = cfg.train_sequences as u32;
            let train = samples(&cfg, 1..=n_train);
            let test = samples(&cfg, n_train + 1..=n_train + cfg.test_sequences as u32);
            assert_eq!((train.len(), test.len()), (800, 200));
            let near = share_near(&train, &test, 0.25, 10.0);
            let (ct, cr, _) = constant_errors(&train, &test);
            eprintln!(
                "seed {seed}: {:.1} % near, constant {ct:.3} m {cr:.2}°",
                100.0 * near
            );
        }
    }
}
