//! The 7-Scenes reader and pose-file parser on good and bad input.

use crate::common::data::*;
use crate::common::scratch::Scratch;
use lieposenet::data::{load_split, parse_pose_text, read_pose_file, DataError, Split};

fn err_text(e: &DataError) -> String {
    e.to_string()
}

const GOOD: &str = "9.9935108e-001\t-1.5060962e-002\t-3.2796362e-002\t6.3051224e-003\n\
                    1.4798594e-002\t9.9984384e-001\t-8.1995986e-003\t5.2838922e-002\n\
                    3.2914832e-002\t7.7089411e-003\t9.9942839e-001\t-4.6038225e-002\n\
                    0.0000000e+000\t0.0000000e+000\t0.0000000e+000\t1.0000000e+000\n";

#[test]
fn loads_scene_sorted_with_right_poses() {
    let s = Scratch::new("ss-good");
    let scene = s.root().join("chess");
    // Sequences listed out of order in the split file; frames written out of order.
    write_scene(&scene, &[(1, 3), (2, 2), (3, 4)], &[3, 1], &[2], 8, 6);
    let train = load_split(&scene, &[], Split::Train).unwrap();
    assert_eq!(train.len(), 7);
    let keys: Vec<(u32, u32)> = train.iter().map(|s| (s.seq, s.frame)).collect();
    assert_eq!(
        keys,
        vec![(1, 0), (1, 1), (1, 2), (3, 0), (3, 1), (3, 2), (3, 3)]
    );
    assert!(train.iter().all(|s| s.scene == "chess"));
    // write_scene numbers frames k = 0.. across seq-01, seq-02, seq-03 in that order.
    let ks = [0usize, 1, 2, 5, 6, 7, 8];
    for (smp, k) in train.iter().zip(ks) {
        assert_pose_close(&smp.pose, &test_pose(k), 1e-9);
        assert!(smp.image.ends_with(format!(
            "seq-{:02}/frame-{:06}.color.png",
            smp.seq, smp.frame
        )));
    }
    let test = load_split(&scene, &[], Split::Test).unwrap();
    assert_eq!(test.len(), 2);
    assert_pose_close(&test[1].pose, &test_pose(4), 1e-9);
}

#[test]
fn folder_of_scenes_and_scene_selection() {
    let s = Scratch::new("ss-multi");
    write_scene(
        &s.root().join("b_scene"),
        &[(1, 2), (2, 1)],
        &[1],
        &[2],
        4,
        4,
    );
    write_scene(
        &s.root().join("a_scene"),
        &[(1, 3), (2, 1)],
        &[1],
        &[2],
        4,
        4,
    );
    std::fs::create_dir_all(s.root().join("not_a_scene")).unwrap();
    let all = load_split(s.root(), &[], Split::Train).unwrap();
    assert_eq!(all.len(), 5);
    assert_eq!(all[0].scene, "a_scene");
    assert_eq!(all[4].scene, "b_scene");
    let only_b = load_split(s.root(), &["b_scene".to_string()], Split::Train).unwrap();
    assert_eq!(only_b.len(), 2);
    let e = load_split(s.root(), &["kitchen".to_string()], Split::Train).unwrap_err();
    let t = err_text(&e);
    assert!(
        t.contains("kitchen") && t.contains("a_scene") && t.contains("b_scene"),
        "{t}"
    );
}

#[test]
fn missing_root_folder() {
    let s = Scratch::new("ss-missing");
    let p = s.root().join("nope");
    let e = load_split(&p, &[], Split::Train).unwrap_err();
    assert_eq!(e.path, p);
    assert!(err_text(&e).contains("no such folder"), "{e}");
}

#[test]
fn folder_without_scenes() {
    let s = Scratch::new("ss-empty");
    let e = load_split(s.root(), &[], Split::Train).unwrap_err();
    assert_eq!(e.path, s.root());
    assert!(e.msg.contains("TrainSplit.txt"), "{e}");
}

#[test]
fn missing_split_file() {
    let s = Scratch::new("ss-nosplit");
    write_scene(s.root(), &[(1, 1)], &[1], &[1], 4, 4);
    std::fs::remove_file(s.root().join("TestSplit.txt")).unwrap();
    let e = load_split(s.root(), &[], Split::Test).unwrap_err();
    assert_eq!(e.path, s.root().join("TestSplit.txt"));
    assert!(e.msg.contains("not found"), "{e}");
    // The train split still loads.
    assert_eq!(load_split(s.root(), &[], Split::Train).unwrap().len(), 1);
}

#[test]
fn split_naming_missing_sequence() {
    let s = Scratch::new("ss-noseq");
    write_scene(s.root(), &[(1, 1)], &[1, 4], &[1], 4, 4);
    let e = load_split(s.root(), &[], Split::Train).unwrap_err();
    assert_eq!(e.path, s.root().join("seq-04"));
    assert!(e.msg.contains("TrainSplit.txt"), "{e}");
}

#[test]
fn malformed_split_line() {
    let s = Scratch::new("ss-badsplit");
    write_scene(s.root(), &[(1, 1)], &[1], &[1], 4, 4);
    std::fs::write(s.root().join("TrainSplit.txt"), "sequence1\n\nseq two\n").unwrap();
    let e = load_split(s.root(), &[], Split::Train).unwrap_err();
    assert_eq!(e.line, Some(3));
    assert!(err_text(&e).contains("TrainSplit.txt:3:"), "{e}");
    assert!(e.msg.contains("seq two"), "{e}");
}

#[test]
fn image_without_pose_file() {
    let s = Scratch::new("ss-nopose");
    write_scene(s.root(), &[(1, 2)], &[1], &[1], 4, 4);
    let pose = s.root().join("seq-01/frame-000001.pose.txt");
    std::fs::remove_file(&pose).unwrap();
    let e = load_split(s.root(), &[], Split::Train).unwrap_err();
    assert_eq!(e.path, pose);
}

#[test]
fn empty_sequence_folder() {
    let s = Scratch::new("ss-emptyseq");
    write_scene(s.root(), &[(1, 1)], &[1, 2], &[1], 4, 4);
    std::fs::create_dir_all(s.root().join("seq-02")).unwrap();
    let e = load_split(s.root(), &[], Split::Train).unwrap_err();
    assert_eq!(e.path, s.root().join("seq-02"));
}

/// Writes `text` as frame 0's pose of a one-frame scene and returns load_split's error.
fn load_with_pose(name: &str, text: &str) -> (Scratch, DataError) {
    let s = Scratch::new(name);
    write_scene(s.root(), &[(1, 1)], &[1], &[1], 4, 4);
    std::fs::write(s.root().join("seq-01/frame-000000.pose.txt"), text).unwrap();
    let e = load_split(s.root(), &[], Split::Train).unwrap_err();
    assert_eq!(e.path, s.root().join("seq-01/frame-000000.pose.txt"), "{e}");
    (s, e)
}

/// A one-frame scene whose pose file holds `text` fails to load, naming line `line` where one
/// is given, with a message holding every one of `phrases`.
fn assert_pose_error(name: &str, text: &str, line: Option<usize>, phrases: &[&str]) {
    let (_s, e) = load_with_pose(name, text);
    if line.is_some() {
        assert_eq!(e.line, line, "{e}");
    }
    assert!(phrases.iter().all(|p| e.msg.contains(p)), "{e}");
}

#[test]
fn pose_too_few_numbers() {
    assert_pose_error(
        "pose-few",
        "1 0 0 0\n0 1 0 0\n0 0 1 0\n",
        None,
        &["expected 16 numbers", "found 12"],
    );
}

#[test]
fn pose_too_many_numbers() {
    assert_pose_error("pose-many", &format!("{GOOD}\n7\n"), Some(6), &[]);
}

#[test]
fn pose_with_text() {
    assert_pose_error(
        "pose-text",
        "1 0 0 0\n0 one 0 0\n0 0 1 0\n0 0 0 1\n",
        Some(2),
        &["'one' is not a number"],
    );
}

#[test]
fn pose_with_nan_and_inf() {
    assert_pose_error(
        "pose-nan",
        "1 0 0 NaN\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
        Some(1),
        &["not a finite number"],
    );
    assert_pose_error(
        "pose-inf",
        "1 0 0 0\n0 1 0 0\n0 0 1 -inf\n0 0 0 1\n",
        Some(3),
        &[],
    );
}

#[test]
fn pose_non_rigid() {
    // Scaled by 1.1: not a rotation.
    assert_pose_error(
        "pose-scale",
        "1.1 0 0 0\n0 1.1 0 0\n0 0 1.1 0\n0 0 0 1\n",
        None,
        &["not orthonormal"],
    );
    // Sheared.
    assert_pose_error(
        "pose-shear",
        "1 0.3 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
        None,
        &["not orthonormal"],
    );
    // A reflection is orthonormal but not a rotation.
    assert_pose_error(
        "pose-refl",
        "-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
        None,
        &["determinant"],
    );
}

#[test]
fn pose_bad_bottom_row() {
    assert_pose_error(
        "pose-bottom",
        "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0.5 0 1\n",
        Some(4),
        &["bottom row"],
    );
}

#[test]
fn pose_not_utf8_and_missing() {
    let s = Scratch::new("pose-bin");
    let p = s.root().join("x.pose.txt");
    std::fs::write(&p, [0xff, 0xfe, 0x00, 0x31]).unwrap();
    let e = read_pose_file(&p).unwrap_err();
    assert_eq!(e.path, p);
    let q = s.root().join("missing.pose.txt");
    let e = read_pose_file(&q).unwrap_err();
    assert_eq!(e.path, q);
    assert!(e.msg.contains("no such file"), "{e}");
}

#[test]
fn approximately_orthonormal_is_repaired() {
    let p = parse_pose_text(GOOD).unwrap();
    let n: f64 = p.q.iter().map(|v| v * v).sum();
    assert!((n - 1.0).abs() < 1e-14);
    // 0.4 % off-orthonormal still passes (KinectFusion-style drift) and becomes exactly rigid.
    let p = parse_pose_text("1.004 0 0 1\n0 0.996 0 2\n0 0 1 3\n0 0 0 1").unwrap();
    assert_eq!(p.t, [1.0, 2.0, 3.0]);
    assert!((p.q[0] - 1.0).abs() < 1e-12, "{p:?}");
    // A single line of 16 numbers is accepted too.
    let one_line = GOOD.split_whitespace().collect::<Vec<_>>().join(" ");
    assert_eq!(
        parse_pose_text(&one_line).unwrap(),
        parse_pose_text(GOOD).unwrap()
    );
}

#[test]
fn round_trip_through_pose_text() {
    for k in 0..20 {
        let p = test_pose(k);
        let back = parse_pose_text(&pose_text(&p)).unwrap();
        assert_pose_close(&back, &p, 1e-9);
    }
}

mod prop {
    use super::*;
    use proptest::prelude::*;

    /// Fails with a message or parses to a finite rigid pose: the fuzz target's checks.
    fn check(text: &str) {
        lieposenet::fuzzing::pose_txt(text.as_bytes());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]

        /// Arbitrary text never panics.
        #[test]
        fn any_text(s in "\\PC{0,200}") {
            check(&s);
        }

        /// Sixteen arbitrary numbers (including huge and tiny) never panic, and whatever passes
        /// is a unit quaternion.
        #[test]
        fn any_sixteen_numbers(v in proptest::collection::vec(prop_oneof![
            -2.0f64..2.0,
            Just(0.0), Just(1.0), Just(-1.0),
            any::<f64>(),
        ], 16)) {
            let text: Vec<String> = v.iter().map(|x| format!("{x:e}")).collect();
            check(&text.join(" "));
        }

        /// A rotation perturbed by up to 1e-3 per entry passes and comes back within 2e-3.
        #[test]
        fn near_rotations_pass(k in 0usize..50, noise in proptest::collection::vec(-1e-3f64..1e-3, 9)) {
            let p = test_pose(k);
            let mut m = p.to_matrix();
            for i in 0..3 {
                for j in 0..3 {
                    m[i][j] += noise[i * 3 + j];
                }
            }
            let text: String = m.iter()
                .map(|r| r.iter().map(|x| format!("{x:.12e} ")).collect::<String>() + "\n")
                .collect();
            let back = parse_pose_text(&text).unwrap();
            assert_pose_close(&back, &p, 2e-3);
        }
    }
}
