//! The synthetic scene renders in the 7-Scenes layout and reads back through load_split.

use crate::common::data::*;
use crate::common::scratch::Scratch;
use lieposenet::data::synth::camera_path;
use lieposenet::data::{load_split, render_scene, render_scene_once, Split, SynthConfig};

fn tiny() -> SynthConfig {
    SynthConfig {
        width: 32,
        height: 24,
        train_sequences: 2,
        test_sequences: 1,
        frames_per_sequence: 6,
        supersample: 1,
        seed: 3,
        ..SynthConfig::default()
    }
}

#[test]
fn renders_and_reads_back() {
    let s = Scratch::new("synth-rt");
    let cfg = tiny();
    let sum = render_scene(s.root(), &cfg).unwrap();
    assert_eq!((sum.train_frames, sum.test_frames), (12, 6));
    assert_eq!(
        std::fs::read_to_string(s.root().join("TrainSplit.txt")).unwrap(),
        "sequence1\nsequence2\n"
    );
    assert_eq!(
        std::fs::read_to_string(s.root().join("TestSplit.txt")).unwrap(),
        "sequence3\n"
    );

    let train = load_split(s.root(), &[], Split::Train).unwrap();
    let test = load_split(s.root(), &[], Split::Test).unwrap();
    assert_eq!((train.len(), test.len()), (12, 6));
    for smp in train.iter().chain(&test) {
        let want = camera_path(&cfg, smp.seq)[smp.frame as usize];
        assert_pose_close(&smp.pose, &want, 1e-8);
        let img = image::open(&smp.image).unwrap();
        assert_eq!((img.width(), img.height()), (32, 24));
        assert_eq!(img.color(), image::ColorType::Rgb8);
        let depth = smp
            .image
            .to_string_lossy()
            .replace(".color.png", ".depth.png");
        let d = image::open(&depth).unwrap();
        assert_eq!(d.color(), image::ColorType::L16);
        // Inside a 4 × 3 × 2.5 m room every pixel sees something between 0.2 m and 5.1 m.
        let d = d.into_luma16();
        assert!(d.pixels().all(|p| (200..=5100).contains(&p.0[0])));
    }
    // Test and train follow different paths.
    assert!(test.iter().all(|t| train.iter().all(|r| r.pose != t.pose)));
}

#[test]
fn rendering_is_deterministic_and_seed_dependent() {
    let a = Scratch::new("synth-a");
    let b = Scratch::new("synth-b");
    let cfg = SynthConfig {
        train_sequences: 1,
        frames_per_sequence: 3,
        ..tiny()
    };
    render_scene(a.root(), &cfg).unwrap();
    render_scene(b.root(), &cfg).unwrap();
    let f = "seq-01/frame-000002.color.png";
    let pa = std::fs::read(a.root().join(f)).unwrap();
    assert_eq!(pa, std::fs::read(b.root().join(f)).unwrap());
    let c = Scratch::new("synth-c");
    render_scene(
        c.root(),
        &SynthConfig {
            seed: 4,
            ..cfg.clone()
        },
    )
    .unwrap();
    assert_ne!(pa, std::fs::read(c.root().join(f)).unwrap());
    // Re-rendering with fewer frames leaves no stale frames behind.
    render_scene(
        a.root(),
        &SynthConfig {
            frames_per_sequence: 2,
            ..cfg
        },
    )
    .unwrap();
    assert_eq!(load_split(a.root(), &[], Split::Train).unwrap().len(), 2);
}

#[test]
fn images_are_textured_not_flat() {
    let s = Scratch::new("synth-tex");
    render_scene(
        s.root(),
        &SynthConfig {
            train_sequences: 1,
            frames_per_sequence: 2,
            ..tiny()
        },
    )
    .unwrap();
    let img = image::open(s.root().join("seq-01/frame-000000.color.png"))
        .unwrap()
        .into_rgb8();
    let mut colours: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    colours.sort();
    colours.dedup();
    assert!(
        colours.len() > 100,
        "only {} distinct colours",
        colours.len()
    );
}

#[test]
fn bad_config_is_an_error() {
    let s = Scratch::new("synth-bad");
    let e = render_scene(s.root(), &SynthConfig { width: 0, ..tiny() }).unwrap_err();
    assert!(e.msg.contains("width"), "{e}");
}

/// Two renders of the built-in-scene kind started together into one folder (two trainings
/// side by side): each sees a complete scene, nothing partial is left beside it, and a later
/// call renders nothing.
#[test]
fn concurrent_renders_into_one_folder_leave_one_complete_scene() {
    let s = Scratch::new("synth-once");
    let out = s.root().join("scene");
    let cfg = tiny();
    let rendered: Vec<bool> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..2)
            .map(|_| sc.spawn(|| render_scene_once(&out, &cfg).unwrap()))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    assert!(
        rendered.iter().any(|&r| r),
        "neither call rendered: {rendered:?}"
    );
    let train = load_split(&out, &[], Split::Train).unwrap();
    let test = load_split(&out, &[], Split::Test).unwrap();
    assert_eq!((train.len(), test.len()), (12, 6));
    let names: Vec<String> = std::fs::read_dir(s.root())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["scene"], "left beside the scene: {names:?}");
    assert!(!render_scene_once(&out, &cfg).unwrap());

    // A render cut short in place (no split file) is replaced by a complete one.
    std::fs::remove_file(out.join("TrainSplit.txt")).unwrap();
    assert!(render_scene_once(&out, &cfg).unwrap());
    assert_eq!(load_split(&out, &[], Split::Train).unwrap().len(), 12);
}
