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

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn packed_gemm_matches_reference(m in 1usize..40, n in 1usize..80, k in 0usize..50, acc in any::<bool>(), seed in 0u64..1000) {
        let val = |i: usize| (((i as u64 * 2654435761 + seed * 97) % 2001) as f32 - 1000.0) / 1000.0;
        let a: Vec<f32> = (0..m * k).map(val).collect();
        let b: Vec<f32> = (0..k * n).map(|i| val(i + 7777)).collect();
        let want = reference(m, n, k, &a, &b);
        for isa in available() {
            let mk = Micro::for_isa(isa);
            let mut pa = vec![f32::NAN; mk.packed_a_len(m, k)];
            let mut pb = vec![f32::NAN; mk.packed_b_len(k, n)];
            mk.pack_a(m, k, &a, k, 1, &mut pa);
            mk.pack_b(k, n, &b, n, 1, &mut pb);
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
