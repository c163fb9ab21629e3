//! The step fixtures' reference tensors (`tests/fixtures/make_parity_fixtures.py`) and the error
//! measures: per tensor, the RMS and max relative error of ours against PyTorch's float64 run,
//! beside PyTorch float32's own (computed by the generator from the full tensors).

use std::collections::HashMap;

/// `tests/fixtures/parity`, or `LIEPOSENET_PARITY_FIXTURES` (a regenerated set).
pub fn dir() -> String {
    std::env::var("LIEPOSENET_PARITY_FIXTURES")
        .unwrap_or_else(|_| format!("{}/tests/fixtures/parity", env!("CARGO_MANIFEST_DIR")))
}

/// One `parity_*` fixture: every tensor as f64 (stored F32 or F64), and the metadata.
pub struct Fixture {
    pub case: String,
    tensors: HashMap<String, Vec<f64>>,
    pub meta: HashMap<String, String>,
}

impl Fixture {
    pub fn load(case: &str) -> Fixture {
        let dir = dir();
        let path = format!("{dir}/{case}.safetensors");
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).expect("header");
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            let d = view.data();
            let v: Vec<f64> = match view.dtype() {
                safetensors::Dtype::F32 => d
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64)
                    .collect(),
                safetensors::Dtype::F64 => d
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
                t => panic!("{case}/{name}: dtype {t:?}"),
            };
            tensors.insert(name, v);
        }
        Fixture {
            case: case.to_string(),
            tensors,
            meta: meta.metadata().clone().unwrap_or_default(),
        }
    }

    pub fn get(&self, key: &str) -> Option<&[f64]> {
        self.tensors.get(key).map(|v| v.as_slice())
    }

    pub fn req(&self, key: &str) -> &[f64] {
        self.get(key)
            .unwrap_or_else(|| panic!("{}: no tensor {key}", self.case))
    }
}

/// Projections per sketch, and the hash key's salt (the generator's `SKETCH_K`, `SKETCH_SALT`).
pub const SKETCH_K: usize = 64;
const SKETCH_SALT: u64 = 0x5EED_0F5C_E7C4;

/// SplitMix64's output function (as `common::Rng`, without the state step).
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^ (z >> 31)
}

/// `Σᵢ s_k(i) vᵢ` for k < 64 in f64, `s_k(i)` = ±1 by bit k of `mix(salt + j·2⁴⁰ + i)`, j the
/// tensor's state-dict index. Each projection of a difference d has `E[p²] = ‖d‖²`, so 64 of
/// them estimate ‖d‖ to ~9% (one σ) and any change of d (a permuted or dropped channel) moves
/// them. Eight signs per table row, so the inner loop is one 8-wide multiply-add per byte.
pub fn sketch(j: usize, v: &[f32]) -> [f64; SKETCH_K] {
    static SIGNS: std::sync::OnceLock<Vec<[f64; 8]>> = std::sync::OnceLock::new();
    let signs = SIGNS.get_or_init(|| {
        (0..256)
            .map(|b| std::array::from_fn(|l| if b >> l & 1 == 1 { 1.0 } else { -1.0 }))
            .collect()
    });
    let key = SKETCH_SALT.wrapping_add((j as u64) << 40);
    let mut acc = [[0.0f64; 8]; 8];
    for (i, &x) in v.iter().enumerate() {
        let h = mix(key.wrapping_add(i as u64));
        let x = x as f64;
        for (b, a) in acc.iter_mut().enumerate() {
            let s = &signs[(h >> (8 * b)) as usize & 255];
            for l in 0..8 {
                a[l] += s[l] * x;
            }
        }
    }
    std::array::from_fn(|k| acc[k / 8][k % 8])
}

/// Ours against the float64 reference on one tensor, beside PyTorch float32 against it.
#[derive(Clone, Debug)]
pub struct Measure {
    /// `<kind>.<name>`: out, dout, loss, after.*, g.*, d.*.
    pub what: String,
    /// `‖ours − ref‖₂ / ‖ref‖₂` (estimated from the sketch for a sketched tensor).
    pub rms: f64,
    /// `max|ours − ref| / max|ref|`; None where only a sketch is stored.
    pub max: Option<f64>,
    pub torch_rms: f64,
    pub torch_max: f64,
    /// Entries left out of the comparison (Adam deltas of a near-zero gradient).
    pub masked: usize,
    /// Of those, the ones that moved by more than lr (set by the caller).
    pub over_lr: usize,
    /// A sketched Adam delta: (entries PyTorch float32 flipped, the flips expected of
    /// PyTorch's gradient error, ‖ref‖₂), for the flip allowance of its bound.
    pub flips: Option<(f64, f64, f64)>,
    /// A quantity computed from the network output alone (the loss and its parameters'
    /// gradients): ‖∂/∂out‖₂ over ‖ref‖₂ and the largest entry's over max|ref|, so that the
    /// output's allowed error bounds its error to first order.
    pub jac: Option<(f64, f64)>,
}

/// Measures `ours` against the fixture's `<q>.<name>` (full) or `<q>s.<name>` (sketch, `j` its
/// state-dict index), with the norms and PyTorch's errors in `<q>n.<name>`. For an Adam delta,
/// the entries `dm.<name>` lists are 0 in the reference; ours is zeroed there too.
pub fn measure(fx: &Fixture, q: &str, name: &str, j: usize, ours: &[f32]) -> Measure {
    let key = |p: &str| {
        if name.is_empty() {
            p.to_string()
        } else {
            format!("{p}.{name}")
        }
    };
    let n = fx.req(&key(&format!("{q}n")));
    let (norm, ref_max, torch_rms, torch_max) = (n[0], n[1], n[2], n[3]);
    let mut ours = ours.to_vec();
    let mut masked = 0;
    if q == "d" {
        if let Some(m) = fx.get(&format!("dm.{name}")) {
            for &i in m {
                ours[i as usize] = 0.0;
            }
            masked = m.len();
        }
    }
    let mut flips = None;
    let (rms, max) = if let Some(r) = fx.get(&key(q)) {
        assert_eq!(r.len(), ours.len(), "{}: {} length", fx.case, key(q));
        let (mut ss, mut mx) = (0.0f64, 0.0f64);
        for (&a, &b) in ours.iter().zip(r) {
            let d = a as f64 - b;
            ss += d * d;
            mx = mx.max(d.abs());
        }
        (ss.sqrt() / norm.max(1e-300), Some(mx / ref_max.max(1e-300)))
    } else {
        let r = fx.req(&key(&format!("{q}s")));
        let s = sketch(j, &ours);
        let ms = s.iter().zip(r).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / SKETCH_K as f64;
        if q == "d" {
            flips = Some((n[5], n[6], norm));
        }
        (ms.sqrt() / norm.max(1e-300), None)
    };
    Measure {
        what: key(q),
        rms,
        max,
        torch_rms,
        torch_max,
        masked,
        over_lr: 0,
        flips,
        jac: None,
    }
}
