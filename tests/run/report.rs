//! `report`: figures are decoded and measured; bad input names the file at fault.

use crate::common::scratch;

use std::fs;
use std::path::{Path, PathBuf};

use lieposenet::report::{report, FIG3_FILE, FIG4_FILE, FIG_HEIGHT, PALETTE};

fn temp_dir(tag: &str) -> PathBuf {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    scratch::dir("report", &format!("{tag}-{nanos}"))
}

/// Writes ROOT/NAME/metrics.json in the trainer's format with one epoch per (t, r) pair.
fn write_run(root: &Path, name: &str, errs: &[(f64, f64)]) -> PathBuf {
    let epochs: Vec<serde_json::Value> = errs
        .iter()
        .enumerate()
        .map(|(i, (t, r))| {
            serde_json::json!({
                "epoch": i + 1, "train_loss": 3.0 - i as f64 * 0.1,
                "median_t_m": t, "median_r_deg": r,
                "scenes": {"synth": [t, r]}, "epoch_seconds": 30.0, "train_img_per_s": 10.0
            })
        })
        .collect();
    let m = serde_json::json!({"config": {"loss": name}, "loss": name, "epochs": epochs});
    let dir = root.join(name);
    fs::create_dir_all(&dir).unwrap();
    fs::write(
        dir.join("metrics.json"),
        serde_json::to_string_pretty(&m).unwrap(),
    )
    .unwrap();
    dir
}

fn count_colour(img: &image::RgbImage, col: [u8; 3], xs: std::ops::Range<u32>) -> usize {
    img.enumerate_pixels()
        .filter(|(x, _, p)| xs.contains(x) && p.0 == col)
        .count()
}

/// Tallest run of pixels of `col` in any one column within `xs`: a bar's height.
fn bar_height(img: &image::RgbImage, col: [u8; 3], xs: std::ops::Range<u32>) -> u32 {
    xs.map(|x| {
        (0..img.height())
            .filter(|&y| img.get_pixel(x, y).0 == col)
            .count() as u32
    })
    .max()
    .unwrap()
}

/// Three runs shaped like the paper's (PoseNet logq vs LiePoseNet L2 / L1), one of them short.
fn three_runs(root: &Path) -> Vec<PathBuf> {
    let curve = |t0: f64, r0: f64, r10: f64, n: usize| -> Vec<(f64, f64)> {
        (1..=n)
            .map(|e| {
                let f = (e as f64 - 1.0) / 9.0;
                (t0 * (1.0 - 0.5 * f), r0 + (r10 - r0) * f)
            })
            .collect()
    };
    vec![
        write_run(root, "logq", &curve(0.20, 30.0, 14.59, 12)),
        write_run(root, "lie-l2", &curve(0.40, 25.0, 9.76, 12)),
        // Only 7 epochs: its bar must show epoch 7.
        write_run(root, "lie-l1", &curve(0.60, 22.0, 8.88, 7)),
    ]
}

#[test]
fn figures_are_written_and_show_every_run() {
    let root = temp_dir("ok");
    let runs = three_runs(&root);
    // A nested output folder that does not exist yet.
    let out = root.join("figs").join("paper");
    let written = report(&runs, &out, 10).unwrap();
    let svg = |f: &str| f.replace(".png", ".svg");
    assert_eq!(
        written,
        vec![
            out.join(FIG4_FILE),
            out.join(FIG3_FILE),
            out.join(svg(FIG4_FILE)),
            out.join(svg(FIG3_FILE)),
        ]
    );
    let mut left: Vec<_> = fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    left.sort();
    let (f3, f4) = (svg(FIG3_FILE), svg(FIG4_FILE));
    assert_eq!(
        left,
        vec![FIG3_FILE, f3.as_str(), FIG4_FILE, f4.as_str()],
        "no temp files remain"
    );
    // The SVG twins name every run (legend of Fig. 4, bar labels of Fig. 3).
    for f in [&written[2], &written[3]] {
        let text = fs::read_to_string(f).unwrap();
        assert!(text.starts_with("<svg"), "{}", f.display());
        for r in &runs {
            let name = r.file_name().unwrap().to_str().unwrap();
            assert!(text.contains(name), "{} lacks {name}", f.display());
        }
    }

    let fig4 = image::open(&written[0]).unwrap().to_rgb8();
    assert_eq!(fig4.height(), FIG_HEIGHT);
    assert!(fig4.width() >= 800, "width {}", fig4.width());
    for (i, col) in PALETTE.iter().take(3).enumerate() {
        // 11 or 6 segments of a 3-px line plus markers: several hundred pixels at least.
        let n = count_colour(&fig4, *col, 0..fig4.width());
        assert!(n > 300, "run {i}: only {n} pixels of its colour");
    }
    assert_eq!(count_colour(&fig4, PALETTE[3], 0..fig4.width()), 0);

    let fig3 = image::open(&written[1]).unwrap().to_rgb8();
    assert_eq!(fig3.height(), FIG_HEIGHT);
    let half = fig3.width() / 2;
    // Rotation at epoch 10 (lie-l1 falls back to its epoch 7: 22 + (8.88-22)*6/9).
    let rot = [14.59, 9.76, 22.0 + (8.88 - 22.0) * 6.0 / 9.0];
    let tra = [
        0.20 * (1.0 - 0.5),
        0.40 * (1.0 - 0.5),
        0.60 * (1.0 - 0.5 * 6.0 / 9.0),
    ];
    for (panel, values, xs) in [
        ("rotation", rot, 0..half),
        ("translation", tra, half..fig3.width()),
    ] {
        let h: Vec<u32> = (0..3)
            .map(|i| bar_height(&fig3, PALETTE[i], xs.clone()))
            .collect();
        assert!(h.iter().all(|&h| h > 20), "{panel}: bars {h:?}");
        // Heights are proportional to the values (same axis, zero baseline), to a pixel or two.
        let scale = h[0] as f64 / values[0];
        for i in 1..3 {
            let want = values[i] * scale;
            assert!(
                (h[i] as f64 - want).abs() <= 2.5,
                "{panel}: bar {i} is {} px, expected about {want:.1} from {values:?} / {h:?}",
                h[i]
            );
        }
    }
    // The orders differ between the panels, so each panel really plots its own quantity.
    let hr: Vec<u32> = (0..3)
        .map(|i| bar_height(&fig3, PALETTE[i], 0..half))
        .collect();
    let ht: Vec<u32> = (0..3)
        .map(|i| bar_height(&fig3, PALETTE[i], half..fig3.width()))
        .collect();
    assert!(hr[0] > hr[2] && hr[2] > hr[1], "rotation bars {hr:?}");
    assert!(ht[2] > ht[1] && ht[1] > ht[0], "translation bars {ht:?}");
    fs::remove_dir_all(&root).unwrap();
}

#[test]
fn null_values_and_a_single_epoch_still_render() {
    let root = temp_dir("null");
    let a = write_run(&root, "one", &[(0.3, 5.0)]);
    let b = write_run(&root, "gappy", &[(0.3, 9.0), (0.2, 8.0), (0.1, 7.0)]);
    // serde_json writes a NaN median as null; the trainer may do so for a diverged epoch.
    let f = b.join("metrics.json");
    let mut m: serde_json::Value = serde_json::from_str(&fs::read_to_string(&f).unwrap()).unwrap();
    m["epochs"][1]["median_r_deg"] = serde_json::Value::Null;
    m["epochs"][2]["median_t_m"] = serde_json::Value::Null;
    fs::write(&f, m.to_string()).unwrap();
    let out = root.join("out");
    let written = report(&[a, b], &out, 3).unwrap();
    let fig4 = image::open(&written[0]).unwrap().to_rgb8();
    assert!(count_colour(&fig4, PALETTE[0], 0..fig4.width()) > 50);
    assert!(count_colour(&fig4, PALETTE[1], 0..fig4.width()) > 50);
    let fig3 = image::open(&written[1]).unwrap().to_rgb8();
    let half = fig3.width() / 2;
    // Run "gappy" at epoch 3 has a rotation but no translation: a bar left, none right.
    assert!(bar_height(&fig3, PALETTE[1], 0..half) > 20);
    assert_eq!(bar_height(&fig3, PALETTE[1], half..fig3.width()), 0);
    assert!(bar_height(&fig3, PALETTE[0], half..fig3.width()) > 20);
    fs::remove_dir_all(&root).unwrap();
}

fn err_of(runs: &[PathBuf], out: &Path, epoch: usize) -> String {
    format!("{:#}", report(runs, out, epoch).unwrap_err())
}

#[test]
fn bad_input_is_an_error_naming_the_file() {
    let root = temp_dir("bad");
    let good = write_run(&root, "good", &[(0.3, 5.0), (0.2, 4.0)]);
    let out = root.join("out");

    let missing = root.join("nothing-here");
    let e = err_of(&[good.clone(), missing.clone()], &out, 10);
    assert!(
        e.contains(&missing.join("metrics.json").display().to_string()),
        "{e}"
    );

    let empty = write_run(&root, "empty", &[]);
    let e = err_of(std::slice::from_ref(&empty), &out, 10);
    assert!(
        e.contains(&empty.join("metrics.json").display().to_string()),
        "{e}"
    );
    assert!(e.contains("no epochs"), "{e}");

    let cases = [
        ("notjson", "{ \"epochs\": [ {\"epoch\": 1,"),
        ("noepochs", "{\"loss\": \"logq\"}"),
        (
            "badvalue",
            r#"{"epochs": [{"epoch": 1, "median_t_m": 0.1, "median_r_deg": "12"}]}"#,
        ),
        (
            "nofield",
            r#"{"epochs": [{"epoch": 1, "median_t_m": 0.1}]}"#,
        ),
        (
            "badepoch",
            r#"{"epochs": [{"epoch": -1, "median_t_m": 0.1, "median_r_deg": 1}]}"#,
        ),
        (
            "twice",
            r#"{"epochs": [{"epoch": 1, "median_t_m": 0.1, "median_r_deg": 1},
                           {"epoch": 1, "median_t_m": 0.1, "median_r_deg": 1}]}"#,
        ),
    ];
    for (name, text) in cases {
        let dir = root.join(name);
        fs::create_dir_all(&dir).unwrap();
        fs::write(dir.join("metrics.json"), text).unwrap();
        let e = err_of(&[good.clone(), dir.clone()], &out, 10);
        assert!(
            e.contains(&dir.join("metrics.json").display().to_string()),
            "{name}: {e}"
        );
    }

    assert!(err_of(&[], &out, 10).contains("no run"));
    assert!(err_of(std::slice::from_ref(&good), &out, 0).contains("at least 1"));
    // Nothing was written by any failed call.
    assert!(!out.exists());
    fs::remove_dir_all(&root).unwrap();
}
