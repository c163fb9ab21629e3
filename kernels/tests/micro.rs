//! Every microkernel path this CPU can run equals a plain triple loop on packed GEMMs of
//! random shapes, including edge tiles and accumulation.

use lieposenet_kernels::micro::{available, Micro};
use proptest::prelude::*;

fn reference(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f64> {
    let mut c = vec![0.0f64; m * n];
    for i in 0..m {
        for j in 0..n {
            c[i * n + j] = (0..k)
                .map(|p| a[i * k + p] as f64 * b[p * n + j] as f64)
                .sum();
        }
    }
    c
}

/// A reproducible value in [-1, 1] for element `i` of a test matrix.
fn val(seed: u64, i: usize) -> f32 {
    (((i as u64 * 2654435761 + seed * 97) % 2001) as f32 - 1000.0) / 1000.0
}

/// Row-major A (m×k) and B (k×n); B's values start `b_shift` elements further along the stream.
fn matrices(m: usize, n: usize, k: usize, seed: u64, b_shift: usize) -> (Vec<f32>, Vec<f32>) {
    let a = (0..m * k).map(|i| val(seed, i)).collect();
    let b = (0..k * n).map(|i| val(seed, i + b_shift)).collect();
    (a, b)
}

/// A (m×k with strides `rsa`, `csa`) and row-major B (k×n) packed for `mk`, in buffers first
/// filled with `fill`.
fn packed(
    mk: &Micro,
    (m, n, k): (usize, usize, usize),
    (a, rsa, csa): (&[f32], usize, usize),
    b: &[f32],
    fill: f32,
) -> (Vec<f32>, Vec<f32>) {
    let mut pa = vec![fill; mk.packed_a_len(m, k)];
    let mut pb = vec![fill; mk.packed_b_len(k, n)];
    mk.pack_a(m, k, a, rsa, csa, &mut pa);
    mk.pack_b(k, n, b, n, 1, &mut pb);
    (pa, pb)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn packed_gemm_matches_reference(m in 1usize..40, n in 1usize..80, k in 0usize..50, acc in any::<bool>(), seed in 0u64..1000) {
        let (a, b) = matrices(m, n, k, seed, 7777);
        let want = reference(m, n, k, &a, &b);
        for mk in Micro::all() {
            let isa = (mk.isa, mk.mr, mk.nr);
            let (pa, pb) = packed(mk, (m, n, k), (&a, k, 1), &b, f32::NAN);
            let rsc = n + 3;
            let init = if acc { 0.5 } else { f32::NAN };
            let mut c = vec![init; m * rsc];
            mk.gemm_packed(m, n, k, &pa, &pb, &mut c, rsc, acc);
            for i in 0..m {
                for j in 0..n {
                    let w = want[i * n + j] + if acc { 0.5 } else { 0.0 };
                    let got = c[i * rsc + j] as f64;
                    prop_assert!((got - w).abs() <= 1e-5 * (k as f64 + 1.0), "{isa:?} ({i},{j}): {got} vs {w}");
                }
                for j in n..rsc.min(c.len() - i * rsc) {
                    let v = c[i * rsc + j];
                    prop_assert!(v.is_nan() || v == 0.5, "{isa:?} wrote outside C at ({i},{j})");
                }
            }
        }
    }
}

/// The guarantee drivers build on: a product split into K-blocks (later blocks accumulating)
/// and computed in edge tiles gives exactly the bits of one full pass, on every path.
#[test]
fn k_blocks_and_edge_tiles_are_bit_exact() {
    let (m, n, k) = (37, 101, 300);
    let (a, b) = matrices(m, n, k, 0, 31);
    for mk in Micro::all() {
        let isa = (mk.isa, mk.mr, mk.nr);
        // A is read column-major here, through the strided packer.
        let at: Vec<f32> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let (pa, pb) = packed(mk, (m, n, k), (&at, 1, m), &b, 0.0);
        let mut one = vec![f32::NAN; m * n];
        mk.gemm_packed(m, n, k, &pa, &pb, &mut one, n, false);
        // Three K-blocks of the same packed panels, addressed by offset as documented.
        let mut split = vec![f32::NAN; m * n];
        for (i, (k0, k1)) in [(0, 100), (100, 101), (101, 300)].into_iter().enumerate() {
            let kc = k1 - k0;
            let mut sa = vec![0.0; mk.packed_a_len(m, kc)];
            let mut sb = vec![0.0; mk.packed_b_len(kc, n)];
            for p in 0..m.div_ceil(mk.mr) {
                sa[p * kc * mk.mr..][..kc * mk.mr]
                    .copy_from_slice(&pa[p * k * mk.mr + k0 * mk.mr..][..kc * mk.mr]);
            }
            for p in 0..n.div_ceil(mk.nr) {
                sb[p * kc * mk.nr..][..kc * mk.nr]
                    .copy_from_slice(&pb[p * k * mk.nr + k0 * mk.nr..][..kc * mk.nr]);
            }
            mk.gemm_packed(m, n, kc, &sa, &sb, &mut split, n, i > 0);
        }
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert!(
            bits(&one) == bits(&split),
            "{isa:?}: K-blocking changed bits"
        );
        let want = reference(m, n, k, &a, &b);
        for (g, w) in one.iter().zip(&want) {
            assert!(
                (*g as f64 - w).abs() <= 1e-5 * k as f64,
                "{isa:?}: {g} vs {w}"
            );
        }
    }
}

/// Edge tiles (masked loads and stores on the SIMD paths, a buffer elsewhere) give the bits of
/// the same elements computed in full tiles over the panels' zero padding, accumulating or
/// not, and leave C's elements past the edge untouched.
#[test]
fn edge_tiles_equal_full_tiles() {
    let (m, n, k) = (37, 101, 50);
    let (a, b) = matrices(m, n, k, 0, 77);
    for mk in Micro::all() {
        let isa = (mk.isa, mk.mr, mk.nr);
        let (mf, nf) = (m.div_ceil(mk.mr) * mk.mr, n.div_ceil(mk.nr) * mk.nr);
        let (pa, pb) = packed(mk, (m, n, k), (&a, k, 1), &b, 0.0);
        for acc in [false, true] {
            let init = |i: usize| if acc { val(0, i + 5) } else { f32::NAN };
            let mut full: Vec<f32> = (0..mf * nf).map(|i| init((i / nf) * n + i % nf)).collect();
            mk.gemm_packed(mf, nf, k, &pa, &pb, &mut full, nf, acc);
            let rsc = n + 5;
            let mut edge: Vec<f32> = (0..m * rsc)
                .map(|i| {
                    if i % rsc < n {
                        init((i / rsc) * n + i % rsc)
                    } else {
                        -7.0
                    }
                })
                .collect();
            mk.gemm_packed(m, n, k, &pa, &pb, &mut edge, rsc, acc);
            for i in 0..m {
                for j in 0..rsc {
                    let got = edge[i * rsc + j];
                    if j < n {
                        assert_eq!(
                            got.to_bits(),
                            full[i * nf + j].to_bits(),
                            "{isa:?} acc {acc} ({i},{j})"
                        );
                    } else {
                        assert_eq!(got, -7.0, "{isa:?} wrote past the edge at ({i},{j})");
                    }
                }
            }
        }
    }
}

/// This machine's SIMD paths are found (so the tests above really cover them).
#[test]
fn detects_simd_paths_where_present() {
    use lieposenet_kernels::micro::Isa;
    let avail = available();
    assert_eq!(avail[0], Isa::Portable);
    #[cfg(target_arch = "x86_64")]
    {
        assert_eq!(
            avail.contains(&Isa::Avx2),
            is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
        );
        assert_eq!(
            avail.contains(&Isa::Avx512),
            is_x86_feature_detected!("avx512f")
        );
    }
    for isa in avail {
        let mk = Micro::for_isa(isa);
        assert_eq!(mk.isa, isa);
    }
    for mk in Micro::all() {
        assert!(mk.mr * mk.nr <= lieposenet_kernels::micro::MAX_TILE);
    }
    // The narrow AVX-512 kernel is among the tested ones where the CPU has AVX-512.
    #[cfg(target_arch = "x86_64")]
    assert_eq!(
        Micro::all()
            .iter()
            .any(|m| m.isa == Isa::Avx512 && m.nr == 32),
        is_x86_feature_detected!("avx512f")
    );
}

/// The transposing packer equals the plain double loop on every path, edges included.
#[test]
fn pack_t_matches_loop() {
    for isa in available() {
        let mk = Micro::for_isa(isa);
        for (rows, cols, w, ss) in [
            (8, 8, 8, 8),
            (5, 3, 6, 7),
            (19, 37, 48, 40),
            (16, 9, 16, 9),
            (0, 4, 8, 1),
        ] {
            let src: Vec<f32> = (0..rows * ss + cols).map(|i| i as f32 + 0.5).collect();
            let mut dst = vec![f32::NAN; cols * w + 3];
            // SAFETY: src holds rows * ss + cols floats; dst holds cols * w (+3 guard).
            unsafe { mk.pack_t(src.as_ptr(), ss, rows, cols, dst.as_mut_ptr(), w) };
            for p in 0..cols {
                for l in 0..w {
                    let want = if l < rows { src[l * ss + p] } else { 0.0 };
                    assert_eq!(
                        dst[p * w + l],
                        want,
                        "{isa:?} {rows}x{cols} w{w} at ({p},{l})"
                    );
                }
            }
            assert!(
                dst[cols * w..].iter().all(|v| v.is_nan()),
                "{isa:?}: wrote past the end"
            );
        }
    }
}
