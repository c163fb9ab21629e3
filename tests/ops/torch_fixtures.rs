//! Sanity checks on the committed PyTorch fixtures (tests/fixtures/torch/, made by
//! tests/fixtures/make_fixtures.py): every file parses, holds the keys its case promises with
//! consistent shapes, a naive f64 conv agrees with the stored conv outputs (so the metadata means
//! what the README says), and the ResNet34 weight formula rebuilt here matches the stored
//! summaries (so the Rust model can build the same weights).

use crate::common::CONV_CASES;
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

struct Fixture {
    tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
    meta: HashMap<String, String>,
}

impl Fixture {
    fn load(path: &Path) -> Fixture {
        let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let st = SafeTensors::deserialize(&bytes)
            .unwrap_or_else(|e| panic!("{}: not safetensors: {e}", path.display()));
        let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
        let meta = header.metadata().clone().unwrap_or_default();
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            assert_eq!(
                view.dtype(),
                Dtype::F32,
                "{}: {name} not f32",
                path.display()
            );
            let data: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            tensors.insert(name, (view.shape().to_vec(), data));
        }
        Fixture { tensors, meta }
    }

    fn shape(&self, k: &str) -> &[usize] {
        &self.get(k).0
    }

    fn data(&self, k: &str) -> &[f32] {
        &self.get(k).1
    }

    fn get(&self, k: &str) -> &(Vec<usize>, Vec<f32>) {
        self.tensors
            .get(k)
            .unwrap_or_else(|| panic!("missing tensor {k} (case {:?})", self.meta.get("case")))
    }

    fn meta_usize(&self, k: &str) -> usize {
        self.meta[k].parse().unwrap()
    }
}

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/torch")
}

fn load(case: &str) -> Fixture {
    Fixture::load(&dir().join(format!("{case}.safetensors")))
}

#[test]
fn every_file_parses_and_names_its_case() {
    let mut n = 0;
    let mut total = 0;
    for entry in std::fs::read_dir(dir()).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("safetensors") {
            continue;
        }
        let f = Fixture::load(&path);
        let stem = path.file_stem().unwrap().to_str().unwrap();
        assert_eq!(f.meta.get("case").map(String::as_str), Some(stem));
        total += std::fs::metadata(&path).unwrap().len();
        n += 1;
    }
    // 15 op and block cases, the ResNet34 step for three seeds, and the bf16 step.
    assert_eq!(n, 21, "expected 21 fixture files");
    assert!(total < 3 << 20, "fixtures grew to {total} bytes");
}

#[test]
fn elementwise_and_pool_cases_have_matching_shapes() {
    let cases = [
        "relu",
        "tanh",
        "maxpool_k3s2p1",
        "maxpool_k3s2p1_noties",
        "avgpool_global",
        "linear",
        "batchnorm2d_train",
        "batchnorm2d_eval",
    ];
    for c in cases {
        let f = load(c);
        assert_eq!(f.shape("y"), f.shape("dy"), "{c}");
        assert_eq!(f.shape("x"), f.shape("dx"), "{c}");
    }
    let f = load("relu");
    let zeros = f.data("x").iter().filter(|v| **v == 0.0).count();
    assert!(zeros > 0, "relu fixture must contain exact zeros");
    let f = load("linear");
    assert_eq!(f.shape("w"), f.shape("dw"));
    assert_eq!(f.shape("b"), f.shape("db"));
    let bn = load("batchnorm2d_train");
    for k in [
        "dweight",
        "dbias",
        "running_mean_after",
        "running_var_after",
    ] {
        assert_eq!(bn.shape(k), &[3]);
    }
}

/// Naive direct convolution in f64; checks stride/padding/kernel metadata and the stored y.
#[test]
fn conv_fixtures_match_a_naive_f64_conv() {
    for c in CONV_CASES {
        let f = load(c);
        let (s, p, k) = (
            f.meta_usize("stride"),
            f.meta_usize("padding"),
            f.meta_usize("kernel"),
        );
        let xs = f.shape("x").to_vec();
        let ws = f.shape("w").to_vec();
        let (n, ci, h, w) = (xs[0], xs[1], xs[2], xs[3]);
        let co = ws[0];
        assert_eq!(ws, vec![co, ci, k, k], "{c}");
        let oh = (h + 2 * p - k) / s + 1;
        let ow = (w + 2 * p - k) / s + 1;
        assert_eq!(f.shape("y"), &[n, co, oh, ow], "{c}");
        assert_eq!(f.shape("dw"), ws.as_slice(), "{c}");
        let (x, wt, y) = (f.data("x"), f.data("w"), f.data("y"));
        let mut worst = 0.0f64;
        for b in 0..n {
            for o in 0..co {
                for r in 0..oh {
                    for q in 0..ow {
                        let mut acc = 0.0f64;
                        for i in 0..ci {
                            for u in 0..k {
                                for v in 0..k {
                                    let (hh, ww) = (
                                        (r * s + u) as isize - p as isize,
                                        (q * s + v) as isize - p as isize,
                                    );
                                    if hh < 0 || ww < 0 || hh >= h as isize || ww >= w as isize {
                                        continue;
                                    }
                                    let xi = ((b * ci + i) * h + hh as usize) * w + ww as usize;
                                    let wi = ((o * ci + i) * k + u) * k + v;
                                    acc += x[xi] as f64 * wt[wi] as f64;
                                }
                            }
                        }
                        let yi = ((b * co + o) * oh + r) * ow + q;
                        worst = worst.max((acc - y[yi] as f64).abs());
                    }
                }
            }
        }
        assert!(worst < 1e-5, "{c}: naive conv differs by {worst}");
    }
}

#[test]
fn basicblock_cases_have_grads_and_after_stats() {
    for (c, train) in [
        ("basicblock_downsample", true),
        ("basicblock_identity", true),
        ("basicblock_eval", false),
    ] {
        let f = load(c);
        assert_eq!(f.shape("y"), f.shape("dy"), "{c}");
        assert_eq!(f.shape("x"), f.shape("dx"), "{c}");
        for name in f.meta["names"].split(',') {
            let stat = name.ends_with("running_mean") || name.ends_with("running_var");
            let shape = f.shape(&format!("param.{name}")).to_vec();
            if stat {
                assert_eq!(
                    f.tensors.contains_key(&format!("after.{name}")),
                    train,
                    "{c} {name}"
                );
            } else {
                assert_eq!(
                    f.shape(&format!("grad.{name}")),
                    shape.as_slice(),
                    "{c} {name}"
                );
            }
        }
    }
}

/// The weight formula documented in make_fixtures.py and in the file's `formula` metadata.
fn formula(name: &str, shape: &[usize], j: usize) -> Vec<f32> {
    let numel: usize = shape.iter().product();
    (0..numel)
        .map(|i| {
            let q = ((i as u64 * i as u64) % 9973) as f64;
            let s = (0.37 * i as f64 + 1.1 * j as f64 + 0.01 * q).sin();
            let v = if name.ends_with("running_mean") {
                0.05 * s
            } else if name.ends_with("running_var") {
                1.0 + 0.2 * s * s
            } else if name.ends_with(".weight") && shape.len() >= 2 {
                (2.0 / (numel as f64 / shape[0] as f64)).sqrt() * s
            } else if name.starts_with("fc.") || name.starts_with("pose_head.") {
                0.01 * s
            } else if name.ends_with(".weight") {
                1.0 + 0.1 * s
            } else {
                0.1 * s
            };
            v as f32
        })
        .collect()
}

#[test]
fn resnet34_formula_reproduces_stored_weight_summaries() {
    // The weights do not depend on the seed (only x and target do): the first fixture's.
    let first = std::fs::read_dir(dir())
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.starts_with("resnet34_step_s"))
        .min()
        .expect("a resnet34_step_s<seed> fixture");
    let f = load(first.strip_suffix(".safetensors").unwrap());
    let names: Vec<&str> = f.meta["names"].split(',').collect();
    let shapes: HashMap<String, Vec<usize>> = serde_json::from_str(&f.meta["shapes"]).unwrap();
    assert_eq!(names.len(), shapes.len());
    assert_eq!(names[0], "conv1.weight");
    assert_eq!(*names.last().unwrap(), "pose_head.bias");
    let mut total = 0usize;
    for (j, name) in names.iter().enumerate() {
        let shape = &shapes[*name];
        let v = formula(name, shape, j);
        total += v.len();
        let n = v.len();
        let stored = f.data(&format!("wsum.{name}"));
        let sum: f64 = v.iter().map(|x| *x as f64).sum();
        let abs: f64 = v.iter().map(|x| x.abs() as f64).sum();
        let tol = 1e-6 * abs.max(1.0);
        assert!(
            (sum - stored[0] as f64).abs() <= tol,
            "{name}: sum {sum} vs {}",
            stored[0]
        );
        assert!(
            (abs - stored[1] as f64).abs() <= tol,
            "{name}: abs {abs} vs {}",
            stored[1]
        );
        for k in 0..8 {
            let idx = k * (n - 1) / 7;
            assert_eq!(v[idx].to_bits(), stored[2 + k].to_bits(), "{name}[{idx}]");
        }
        let is_param = !(name.ends_with("running_mean") || name.ends_with("running_var"));
        for prefix in if is_param {
            ["gsum", "adam"]
        } else {
            ["after", "after"]
        } {
            assert_eq!(
                f.shape(&format!("{prefix}.{name}")),
                &[10],
                "{prefix}.{name}"
            );
        }
    }
    // resnet34 (21.28M) + fc 512*2048+2048 + pose_head 2048*28+28, BN buffers included
    assert!(total > 22_000_000 && total < 23_000_000, "{total} values");
    assert_eq!(f.shape("out"), &[2, 28]);
    assert_eq!(f.shape("loss"), &[1]);
}
