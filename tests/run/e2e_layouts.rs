//! One checkpoint evaluated on the same frames written in every layout gives the same results,
//! and a run on bad data stops with the file named and leaves nothing behind; all through the
//! command line, as users run it.

use crate::cli::{ok, run};
use crate::common::scratch;

use std::path::Path;

const LAYOUTS: [(&str, &[&str]); 4] = [
    ("7scenes", &["--format", "7scenes"]),
    ("cambridge", &["--format", "cambridge"]),
    ("colmap", &["--format", "colmap"]),
    ("colmap-bin", &["--format", "colmap", "--colmap-binary"]),
];

/// `synth` of one small scene, JPEG frames, into `d/LAYOUT/scene` for every layout.
fn synth_all(d: &Path) {
    for (name, flags) in LAYOUTS {
        let out = format!("{name}/scene");
        let mut args = vec![
            "synth", "--out", &out, "--width", "48", "--height", "36", "--frames", "8", "--jpeg",
            "90",
        ];
        args.extend_from_slice(flags);
        ok(&run(&args, d));
    }
}

/// `predict --data`'s entries without the image paths (which differ by layout) and ground
/// truths, and the ground truths apart (equal to 1e-12, not to the bit: each layout states the
/// pose in its own parametrisation).
fn predicted(json: &str) -> (Vec<serde_json::Value>, Vec<f64>) {
    let v: serde_json::Value = serde_json::from_str(json).unwrap();
    let mut truths = Vec::new();
    let entries = v
        .as_array()
        .unwrap()
        .iter()
        .map(|e| {
            let mut e = e.clone();
            let m = e.as_object_mut().unwrap();
            m.remove("image");
            for k in ["true_translation", "true_quaternion_wxyz"] {
                let t = m.remove(k).unwrap();
                truths.extend(t.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()));
            }
            e
        })
        .collect();
    (entries, truths)
}

#[test]
fn one_checkpoint_scores_the_same_in_every_layout() {
    let d = scratch::dir("layouts", "eval");
    synth_all(&d);
    let train = [
        "train",
        "--data",
        "7scenes/scene",
        "--loss",
        "lie-full",
        "--arch",
        "resnet18",
        "--hidden",
        "32",
        "--size",
        "32",
        "--batch",
        "8",
        "--epochs",
        "1",
        "--out",
        "runs/a",
        "--quiet",
    ];
    ok(&run(&train, &d));
    let mut tables = Vec::new();
    let mut preds = Vec::new();
    for (name, _) in LAYOUTS {
        let data = format!("{name}/scene");
        tables.push(ok(&run(&["eval", "runs/a", "--data", &data], &d)));
        let p = ok(&run(
            &["predict", "--checkpoint", "runs/a", "--data", &data],
            &d,
        ));
        preds.push(predicted(&p));
    }
    assert!(tables[0].contains("| scene |"), "{}", tables[0]);
    for (i, (name, _)) in LAYOUTS.iter().enumerate().skip(1) {
        assert_eq!(tables[i], tables[0], "eval on the {name} layout");
        assert!(preds[i].0 == preds[0].0, "predict on the {name} layout");
        let worst = (preds[i].1.iter().zip(&preds[0].1))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst <= 1e-12, "{name}: ground truth off by {worst:e}");
    }
    assert_eq!(preds[0].0.len(), 8);
    // Training on another layout reads the same samples: the run's first epoch is identical.
    let mut cam = train.to_vec();
    cam[2] = "cambridge/scene";
    cam[16] = "runs/b";
    ok(&run(&cam, &d));
    let metrics = |r: &str| -> Vec<serde_json::Value> {
        let t = std::fs::read_to_string(d.join(r).join("metrics.json")).unwrap();
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        // Wall times differ; what was learned and measured must not.
        v["epochs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| serde_json::json!([e["train_loss"], e["median_t_m"], e["median_r_deg"]]))
            .collect()
    };
    assert_eq!(metrics("runs/a"), metrics("runs/b"));
}

#[test]
fn bad_data_stops_the_run_naming_the_file_and_writes_nothing() {
    let d = scratch::dir("layouts", "bad");
    synth_all(&d);
    let list = d.join("cambridge/scene/dataset_train.txt");
    let t = std::fs::read_to_string(&list).unwrap();
    std::fs::write(&list, t.replacen(" 0.", " 0.x", 1)).unwrap();
    let o = run(
        &[
            "train",
            "--data",
            "cambridge/scene",
            "--epochs",
            "1",
            "--out",
            "runs/bad/seed-0",
            "--quiet",
        ],
        &d,
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("dataset_train.txt:4: '0.x") && err.contains("is not a number"),
        "{err}"
    );
    assert!(!d.join("runs").exists(), "a failed run left its folder");
    // A COLMAP test.txt naming an image the model lacks, through eval's --data.
    let test = d.join("colmap/scene/test.txt");
    std::fs::write(&test, "seq-07/frame-000000.jpg\n").unwrap();
    let o = run(
        &[
            "predict",
            "--checkpoint",
            "nowhere",
            "--data",
            "colmap/scene",
        ],
        &d,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains(
            "test.txt:1: names image seq-07/frame-000000.jpg, which the model does not hold"
        ),
        "{err}"
    );
}
