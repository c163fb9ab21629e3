//! In-process robustness check standing in for the fuzz targets on stable: truncations and
//! random byte flips of real fixtures must give `Ok` or `Err`, never a panic.

use crate::common::io::*;
use lieposenet::io::{parse_pth_bytes, parse_safetensors_bytes, parse_weights_bytes, Checkpoint};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::panic::{catch_unwind, AssertUnwindSafe};

/// Runs every parser on `bytes`; on a panic, reports which input caused it.
fn no_panic(bytes: &[u8], what: &str) {
    let r = catch_unwind(AssertUnwindSafe(|| {
        let _ = parse_pth_bytes(bytes, "fuzz.pth");
        let _ = parse_safetensors_bytes(bytes, "fuzz.safetensors");
        let _ = parse_weights_bytes(bytes, "fuzz.bin");
        let _ = Checkpoint::from_bytes(bytes, "fuzz.ck");
    }));
    if r.is_err() {
        let dump = std::env::temp_dir().join("lieposenet-io-crash.bin");
        std::fs::write(&dump, bytes).unwrap();
        panic!(
            "parser panicked on {what}; input saved to {}",
            dump.display()
        );
    }
}

fn mutate(rng: &mut StdRng, src: &[u8]) -> Vec<u8> {
    let mut b = src.to_vec();
    for _ in 0..rng.gen_range(1..=4) {
        if b.is_empty() {
            break;
        }
        let i = rng.gen_range(0..b.len());
        match rng.gen_range(0..4) {
            0 => b[i] ^= 1 << rng.gen_range(0..8),
            1 => b[i] = rng.gen(),
            // Extreme values are what length and size fields are most sensitive to.
            2 => b[i] = [0x00, 0xff, 0x7f, 0x80][rng.gen_range(0..4)],
            _ => {
                let end = (i + rng.gen_range(1..16)).min(b.len());
                b.drain(i..end);
            }
        }
    }
    b
}

#[test]
fn pth_truncations_and_flips() {
    let src = std::fs::read(fixture("dtypes.pth")).unwrap();
    for n in 0..src.len() {
        no_panic(&src[..n], &format!("dtypes.pth cut at {n}"));
    }
    let mut rng = StdRng::seed_from_u64(1);
    for i in 0..3000 {
        no_panic(&mutate(&mut rng, &src), &format!("dtypes.pth mutation {i}"));
    }
    // The large fixture, cut at a spread of places.
    let big = std::fs::read(fixture("resnet34_stem_layer1.pth")).unwrap();
    for k in 0..40 {
        let n = big.len() * k / 40 + k;
        no_panic(&big[..n.min(big.len())], &format!("resnet pth cut at {n}"));
    }
}

/// Mutating the zip directly mostly trips its CRC check; re-zipping a mutated data.pkl or
/// storage drives the pickle interpreter and the tensor builder with well-formed archives.
#[test]
fn pickle_and_storage_mutations_inside_valid_zips() {
    for fixture_name in ["dtypes.pth", "nested.pth", "module.pth"] {
        let src = std::fs::read(fixture(fixture_name)).unwrap();
        let entries = unzip(&src);
        let (pkl_idx, pkl) = entries
            .iter()
            .enumerate()
            .find(|(_, (n, _))| n.ends_with("data.pkl"))
            .map(|(i, (_, d))| (i, d.clone()))
            .unwrap();
        let with_pkl = |p: Vec<u8>| {
            let mut e = entries.clone();
            e[pkl_idx].1 = p;
            make_zip(&e)
        };
        for n in 0..pkl.len() {
            no_panic(
                &with_pkl(pkl[..n].to_vec()),
                &format!("{fixture_name} data.pkl cut at {n}"),
            );
        }
        let mut rng = StdRng::seed_from_u64(2);
        for i in 0..1500 {
            no_panic(
                &with_pkl(mutate(&mut rng, &pkl)),
                &format!("{fixture_name} pkl mutation {i}"),
            );
        }
        // Storages shortened to every length up to 40 bytes.
        for n in 0..40 {
            let e: Vec<_> = entries
                .iter()
                .map(|(name, d)| {
                    let d = if name.contains("/data/") {
                        d[..n.min(d.len())].to_vec()
                    } else {
                        d.clone()
                    };
                    (name.clone(), d)
                })
                .collect();
            no_panic(
                &make_zip(&e),
                &format!("{fixture_name} storages cut at {n}"),
            );
        }
    }
}

#[test]
fn safetensors_truncations_and_flips() {
    for name in [
        "dtypes_expected.safetensors",
        "resnet34_stem_layer1_io.safetensors",
    ] {
        let src = std::fs::read(fixture(name)).unwrap();
        let step = (src.len() / 2000).max(1);
        for n in (0..src.len()).step_by(step) {
            no_panic(&src[..n], &format!("{name} cut at {n}"));
        }
        let mut rng = StdRng::seed_from_u64(3);
        for i in 0..2000 {
            // Concentrate on the header, where structure lives.
            let hdr =
                (8 + u64::from_le_bytes(src[..8].try_into().unwrap()) as usize).min(src.len());
            let mut m = mutate(&mut rng, &src[..hdr]);
            m.extend_from_slice(&src[hdr..]);
            no_panic(&m, &format!("{name} header mutation {i}"));
        }
    }
}
