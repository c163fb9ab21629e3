//! The Cambridge Landmarks and COLMAP readers: the same rendered frames in every layout read
//! back as the same samples, and each kind of bad input gets its own named error.

use crate::common::data::{all_layouts, tiny_scene_as};
use crate::common::scratch::Scratch;
use lieposenet::data::{
    load_split, load_split_with, DataError, DataFormat, Layout, Sample, Split, SynthOutput,
};
use std::path::{Path, PathBuf};

fn assert_same(a: &[Sample], b: &[Sample], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: sample count");
    for (x, y) in a.iter().zip(b) {
        assert_eq!(
            (&x.scene, x.seq, x.frame),
            (&y.scene, y.seq, y.frame),
            "{what}"
        );
        for k in 0..3 {
            assert!((x.pose.t[k] - y.pose.t[k]).abs() <= 1e-12, "{what}: t {k}");
        }
        for k in 0..4 {
            assert!((x.pose.q[k] - y.pose.q[k]).abs() <= 1e-12, "{what}: q {k}");
        }
        let (fx, fy) = (
            std::fs::read(&x.image).unwrap(),
            std::fs::read(&y.image).unwrap(),
        );
        assert!(
            fx == fy,
            "{what}: {} and {} differ",
            x.image.display(),
            y.image.display()
        );
    }
}

/// Every layout (and both COLMAP model encodings), PNG and JPEG: the same samples in the same
/// order, poses to 1e-12, the same image bytes.
#[test]
fn every_layout_reads_back_the_same_samples() {
    let s = Scratch::new("layouts-same");
    for jpeg in [None, Some(90)] {
        let mut reference: Option<(Vec<Sample>, Vec<Sample>)> = None;
        for (name, how) in all_layouts(jpeg) {
            // The same leaf name, so the scene names agree too.
            let dir = tiny_scene_as(&s.path(&format!("{name}-{jpeg:?}/scene")), 5, how);
            let train = load_split(&dir, &[], Split::Train).unwrap();
            let test = load_split(&dir, &[], Split::Test).unwrap();
            assert_eq!((train.len(), test.len()), (10, 5), "{name}");
            match &reference {
                None => reference = Some((train, test)),
                Some((rt, rs)) => {
                    assert_same(rt, &train, &format!("{name} train"));
                    assert_same(rs, &test, &format!("{name} test"));
                }
            }
        }
    }
}

/// The writer's IMAGE_IDs run against name order (so the reader's order is the names', not the
/// file's), in the text and the binary model.
#[test]
fn colmap_images_are_ordered_by_name_not_id() {
    let s = Scratch::new("colmap-order");
    let dir = tiny_scene_as(&s.path("scene"), 4, all_layouts(None)[2].1);
    let text = std::fs::read_to_string(dir.join("sparse/0/images.txt")).unwrap();
    let first = text.lines().find(|l| !l.starts_with('#')).unwrap();
    assert!(
        first.starts_with("1 ") && first.ends_with("seq-03/frame-000003.png"),
        "{first}"
    );
    let test = load_split(&dir, &[], Split::Test).unwrap();
    let frames: Vec<u32> = test.iter().map(|s| s.frame).collect();
    assert_eq!(frames, vec![0, 1, 2, 3]);
    assert!(test[0].image.ends_with("images/seq-03/frame-000000.png"));
}

/// Without test.txt and train.txt, every Nth image by name is a test image, the rest train.
#[test]
fn colmap_without_lists_holds_out_every_nth_image() {
    let s = Scratch::new("colmap-nth");
    let dir = tiny_scene_as(&s.path("scene"), 8, all_layouts(None)[3].1);
    std::fs::remove_file(dir.join("test.txt")).unwrap();
    std::fs::remove_file(dir.join("train.txt")).unwrap();
    // 24 images by name: seq-01 (8), seq-02 (8), seq-03 (8); every 8th is the first of each.
    let layout = Layout::default();
    let test = load_split_with(&dir, &[], Split::Test, &layout).unwrap();
    let keys: Vec<(u32, u32)> = test.iter().map(|s| (s.seq, s.frame)).collect();
    assert_eq!(keys, vec![(1, 0), (2, 0), (3, 0)]);
    assert!(test[1].image.ends_with("seq-02/frame-000000.png"));
    let train = load_split_with(&dir, &[], Split::Train, &layout).unwrap();
    assert_eq!(train.len(), 21);
    let every3 = Layout {
        test_every: 3,
        ..layout
    };
    assert_eq!(
        load_split_with(&dir, &[], Split::Test, &every3)
            .unwrap()
            .len(),
        8
    );
    let e = load_split_with(
        &dir,
        &[],
        Split::Test,
        &Layout {
            test_every: 0,
            ..layout
        },
    );
    assert!(e.unwrap_err().to_string().contains("--test-every"));
}

/// Scenes of different layouts side by side under one parent, and `--format` choosing.
#[test]
fn a_folder_of_scenes_of_several_layouts() {
    let s = Scratch::new("layouts-mixed");
    let ls = all_layouts(None);
    tiny_scene_as(&s.path("a_cam"), 3, ls[1].1);
    tiny_scene_as(&s.path("b_col"), 3, ls[2].1);
    tiny_scene_as(&s.path("c_7s"), 3, ls[0].1);
    let all = load_split(s.root(), &[], Split::Test).unwrap();
    let names: Vec<&str> = all.iter().map(|x| x.scene.as_str()).collect();
    assert_eq!(
        names,
        ["a_cam"; 3]
            .iter()
            .chain(&["b_col"; 3])
            .chain(&["c_7s"; 3])
            .copied()
            .collect::<Vec<_>>()
    );
    let only = Layout {
        format: Some(DataFormat::Colmap),
        ..Layout::default()
    };
    let col = load_split_with(s.root(), &[], Split::Test, &only).unwrap();
    assert!(col.iter().all(|x| x.scene == "b_col"));
    // A Cambridge scene read as COLMAP: the error says what it is.
    let e = load_split_with(&s.path("a_cam"), &[], Split::Test, &only).unwrap_err();
    assert!(
        e.to_string()
            .contains("this folder is a Cambridge Landmarks scene"),
        "{e}"
    );
    // A folder of two layouts at once must be told which.
    std::fs::write(s.path("a_cam/TrainSplit.txt"), "sequence1\n").unwrap();
    let e = load_split(&s.path("a_cam"), &[], Split::Test).unwrap_err();
    assert!(e.to_string().contains("choose one with --format"), "{e}");
}

/// Cambridge's convention: the file's `X Y Z` is the camera centre, `W P Q R` the
/// world-to-camera rotation; the sample is camera-to-world.
#[test]
fn cambridge_poses_are_inverted_to_camera_to_world() {
    let s = Scratch::new("cam-conv");
    std::fs::create_dir_all(s.path("seq1")).unwrap();
    image::RgbImage::new(4, 4)
        .save(s.path("seq1/frame00001.png"))
        .unwrap();
    // A quarter turn about z (world-to-camera), slightly off unit norm (within 1e-3).
    let h = std::f64::consts::FRAC_1_SQRT_2 * 1.0004;
    let text = format!("Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\nseq1/frame00001.png 1.5 -2 3 {h} 0 0 {h}\n");
    std::fs::write(s.path("dataset_test.txt"), text).unwrap();
    let t = load_split(s.root(), &[], Split::Test).unwrap();
    assert_eq!(t[0].pose.t, [1.5, -2.0, 3.0]);
    let q = t[0].pose.q;
    let r = std::f64::consts::FRAC_1_SQRT_2;
    let want = [r, 0.0, 0.0, -r];
    assert!(
        q.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-15),
        "{q:?}"
    );
    assert_eq!((t[0].seq, t[0].frame), (1, 0));
}

// ---- bad input: each gets its named error ----

fn cambridge_scene(s: &Scratch) -> PathBuf {
    tiny_scene_as(&s.path("scene"), 3, all_layouts(None)[1].1)
}

fn colmap_scene(s: &Scratch, binary: bool) -> PathBuf {
    tiny_scene_as(
        &s.path("scene"),
        3,
        all_layouts(None)[if binary { 3 } else { 2 }].1,
    )
}

fn edit(path: &Path, f: impl FnOnce(String) -> String) {
    let t = std::fs::read_to_string(path).unwrap();
    std::fs::write(path, f(t)).unwrap();
}

fn test_err(dir: &Path) -> DataError {
    load_split(dir, &[], Split::Test).unwrap_err()
}

/// `(error, file it must name, line, words it must hold)`.
fn expect(e: DataError, file: &Path, line: Option<usize>, words: &str) {
    assert_eq!(e.path, file, "{e}");
    assert_eq!(e.line, line, "{e}");
    assert!(e.to_string().contains(words), "{e} lacks '{words}'");
}

#[test]
fn cambridge_bad_input_is_named() {
    let s = Scratch::new("cam-bad");
    let dir = cambridge_scene(&s);
    let f = dir.join("dataset_test.txt");
    let good = std::fs::read_to_string(&f).unwrap();
    let put = |t: String| std::fs::write(&f, t).unwrap();
    // Line 5 is the second image.
    let line5 = |good: &str, new: &str| {
        let mut l: Vec<String> = good.lines().map(String::from).collect();
        l[4] = new.to_string();
        l.join("\n") + "\n"
    };
    let second = good.lines().nth(4).unwrap().to_string();
    let fields: Vec<&str> = second.split_whitespace().collect();

    put(line5(&good, &fields[..7].join(" ")));
    expect(test_err(&dir), &f, Some(5), "found 7 fields");
    put(line5(&good, &second.replace(fields[2], "abc")));
    expect(test_err(&dir), &f, Some(5), "'abc' is not a number");
    put(line5(&good, &second.replace(fields[2], "NaN")));
    expect(test_err(&dir), &f, Some(5), "not a finite number");
    let mut bad_q = fields.clone();
    bad_q[4] = "0.9";
    put(line5(&good, &bad_q.join(" ")));
    expect(test_err(&dir), &f, Some(5), "not 1 within");
    put(line5(
        &good,
        &good.lines().nth(3).unwrap().replace('\n', ""),
    ));
    expect(test_err(&dir), &f, Some(5), "named twice (first on line 4)");
    put(line5(&good, &second.replace("seq3/", "../")));
    expect(test_err(&dir), &f, Some(5), "must be relative");
    put(good.lines().take(3).collect::<Vec<_>>().join("\n") + "\n");
    expect(test_err(&dir), &f, None, "lists no image");
    put("Visual Landmark Dataset V1\n".into());
    expect(test_err(&dir), &f, None, "header lines");
    put(good.clone());
    let img = dir.join(fields[0]);
    std::fs::remove_file(&img).unwrap();
    let e = test_err(&dir);
    expect(e.clone(), &f, Some(5), "image not found");
    assert!(e.to_string().contains(&img.display().to_string()), "{e}");
}

#[test]
fn colmap_text_bad_input_is_named() {
    let s = Scratch::new("col-bad");
    let dir = colmap_scene(&s, false);
    let images = dir.join("sparse/0/images.txt");
    let good = std::fs::read_to_string(&images).unwrap();
    // Line 5 is the first image line (after four comment lines).
    let first = good.lines().nth(4).unwrap().to_string();
    let toks: Vec<&str> = first.split_whitespace().collect();
    let with_first = |new: &str| good.replacen(&first, new, 1);
    let err = |t: String| {
        std::fs::write(&images, t).unwrap();
        test_err(&dir)
    };
    expect(
        err(with_first(&first.replacen(toks[5], "x1", 1))),
        &images,
        Some(5),
        "'x1' is not a number",
    );
    let mut q = toks.clone();
    q[1] = "0.5";
    expect(
        err(with_first(&q.join(" "))),
        &images,
        Some(5),
        "not 1 within",
    );
    expect(
        err(with_first(&toks[..8].join(" "))),
        &images,
        Some(5),
        "found 8 fields",
    );
    let mut cam = toks.clone();
    cam[8] = "7";
    let e = err(with_first(&cam.join(" ")));
    expect(e, &images, None, "CAMERA_ID 7 of image");
    // The second image line named like the first.
    let second = good.lines().nth(6).unwrap().to_string();
    let renamed = format!("{} {}", second.rsplit_once(' ').unwrap().0, toks[9]);
    let e = err(good.replacen(&second, &renamed, 1));
    expect(e, &images, None, "is named twice (first at line 5)");
    let mut id = second.split_whitespace().collect::<Vec<_>>();
    id[0] = toks[0];
    expect(
        err(good.replacen(&second, &id.join(" "), 1)),
        &images,
        None,
        "IMAGE_ID 1 is used twice",
    );
    std::fs::write(&images, &good).unwrap();

    // test.txt naming an image the model lacks; listing one twice; listing none.
    let list = dir.join("test.txt");
    let tgood = std::fs::read_to_string(&list).unwrap();
    edit(&list, |t| t + "seq-09/frame-000000.png\n");
    expect(
        test_err(&dir),
        &list,
        Some(4),
        "which the model does not hold",
    );
    std::fs::write(&list, format!("{tgood}{}\n", tgood.lines().next().unwrap())).unwrap();
    expect(
        test_err(&dir),
        &list,
        Some(4),
        "listed twice (first on line 1)",
    );
    std::fs::write(&list, "\n# nothing\n").unwrap();
    expect(test_err(&dir), &list, None, "lists no image");
    // An image in both lists.
    std::fs::write(&list, &tgood).unwrap();
    let train = dir.join("train.txt");
    edit(&train, |t| t + tgood.lines().next().unwrap() + "\n");
    let e = load_split(&dir, &[], Split::Train).unwrap_err();
    expect(
        e,
        &train,
        None,
        "in both the training split and the test split",
    );
    edit(&train, |t| {
        t.lines().take(6).map(|l| format!("{l}\n")).collect()
    });

    // A missing image file: named, with the model it is listed in.
    let img = dir.join("images/seq-03/frame-000001.png");
    std::fs::remove_file(&img).unwrap();
    expect(test_err(&dir), &img, None, "image not found");
    // A missing camera file.
    std::fs::remove_file(dir.join("sparse/0/cameras.txt")).unwrap();
    expect(
        test_err(&dir),
        &dir.join("sparse/0/cameras.txt"),
        None,
        "camera file not found",
    );
}

#[test]
fn colmap_cameras_text_bad_input_is_named() {
    let s = Scratch::new("col-cam-bad");
    let dir = colmap_scene(&s, false);
    let cams = dir.join("sparse/0/cameras.txt");
    let good = std::fs::read_to_string(&cams).unwrap();
    let err = |t: String| {
        std::fs::write(&cams, t).unwrap();
        test_err(&dir)
    };
    expect(
        err(good.replace("PINHOLE", "WARP_DRIVE")),
        &cams,
        Some(4),
        "unknown camera model 'WARP_DRIVE'",
    );
    expect(
        err(good.replace(" 12\n", "\n")),
        &cams,
        Some(4),
        "a PINHOLE camera has 4 parameters, found 3",
    );
    expect(
        err(good.clone() + good.lines().nth(3).unwrap()),
        &cams,
        Some(5),
        "defined twice",
    );
}

/// Every truncation of a binary model, and a count that promises more than the file holds,
/// is an error naming the file and the byte; never a panic or a huge allocation.
#[test]
fn colmap_binary_truncated_or_corrupt_is_named() {
    use lieposenet::data::colmap::{parse_cameras_bin, parse_images_bin};
    let s = Scratch::new("col-bin-bad");
    let dir = colmap_scene(&s, true);
    let ip = dir.join("sparse/0/images.bin");
    let cp = dir.join("sparse/0/cameras.bin");
    let (ib, cb) = (std::fs::read(&ip).unwrap(), std::fs::read(&cp).unwrap());
    assert_eq!(parse_images_bin(&ib, &ip).unwrap().len(), 9);
    for n in 0..ib.len() {
        let e = parse_images_bin(&ib[..n], &ip).unwrap_err();
        assert_eq!(e.path, ip);
        assert!(e.msg.starts_with("byte "), "{e}");
    }
    for n in 0..cb.len() {
        let e = parse_cameras_bin(&cb[..n], &cp).unwrap_err();
        assert!(e.msg.contains("truncated"), "{e}");
    }
    // 2⁶⁴ − 1 images in a file of a few hundred bytes.
    let mut huge = ib.clone();
    huge[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    let e = parse_images_bin(&huge, &ip).unwrap_err();
    assert!(e.msg.contains("byte 0: file truncated or corrupt"), "{e}");
    // A trailing byte; an unknown camera model; a non-finite pose.
    let mut long = ib.clone();
    long.push(0);
    assert!(parse_images_bin(&long, &ip)
        .unwrap_err()
        .msg
        .contains("1 bytes after"));
    let mut model = cb.clone();
    model[12..16].copy_from_slice(&99u32.to_le_bytes());
    assert!(parse_cameras_bin(&model, &cp)
        .unwrap_err()
        .msg
        .contains("unknown camera model id 99"));
    let mut nan = ib.clone();
    nan[12..20].copy_from_slice(&f64::NAN.to_le_bytes());
    assert!(parse_images_bin(&nan, &ip)
        .unwrap_err()
        .msg
        .contains("not a finite number"));
    // Through the reader: the file named.
    std::fs::write(&ip, &ib[..ib.len() - 3]).unwrap();
    expect(test_err(&dir), &ip, None, "truncated");
}

/// A scene whose test split is empty gets an error naming it, not an empty run.
#[test]
fn an_empty_colmap_split_is_named() {
    let s = Scratch::new("col-empty");
    let dir = colmap_scene(&s, false);
    std::fs::remove_file(dir.join("test.txt")).unwrap();
    // Every image is listed for training, and every 8th is a test image: both at once.
    let e = load_split(&dir, &[], Split::Train).unwrap_err();
    assert!(e.to_string().contains("in both the training split"), "{e}");
    std::fs::remove_file(dir.join("train.txt")).unwrap();
    let one = Layout {
        test_every: 1,
        ..Layout::default()
    };
    let e = load_split_with(&dir, &[], Split::Train, &one).unwrap_err();
    expect(
        e,
        &dir,
        None,
        "the train split of this COLMAP scene is empty",
    );
}

/// The sample type is the same for every layout: a check that the public API names it once.
#[allow(dead_code)]
fn _api(_: SynthOutput) {}
