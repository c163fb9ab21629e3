//! The safe GEMM wrapper against the triple loop, on strided and transposed operands,
//! plus its bounds and aliasing checks and the bitwise equality of its parallel split.

mod common;

use common::{assert_close, Rng};
use lieposenet_kernels::gemm::{sgemm, Gemm, MatMut, MatRef};
use lieposenet_kernels::naive;
use proptest::prelude::*;

/// How a rows×cols matrix is laid out in its buffer.
#[derive(Clone, Copy, Debug)]
enum Layout {
    RowMajor {
        pad: usize,
    },
    ColMajor {
        pad: usize,
    },
    /// Both strides non-unit: every other element of a wider row-major matrix.
    Strided,
}

impl Layout {
    fn strides(self, rows: usize, cols: usize) -> (isize, isize) {
        match self {
            Layout::RowMajor { pad } => ((cols + pad) as isize, 1),
            Layout::ColMajor { pad } => (1, (rows + pad) as isize),
            Layout::Strided => ((2 * cols + 1) as isize, 2),
        }
    }

    /// Elements the buffer needs (plus some slack that must stay untouched).
    fn len(self, rows: usize, cols: usize) -> usize {
        let (rs, cs) = self.strides(rows, cols);
        if rows == 0 || cols == 0 {
            return 3;
        }
        (rows - 1) * rs as usize + (cols - 1) * cs as usize + 1 + 3
    }
}

fn any_layout() -> impl Strategy<Value = Layout> {
    prop_oneof![
        (0..3usize).prop_map(|pad| Layout::RowMajor { pad }),
        (0..3usize).prop_map(|pad| Layout::ColMajor { pad }),
        Just(Layout::Strided),
    ]
}

fn scalar() -> impl Strategy<Value = f32> {
    prop_oneof![Just(0.0f32), Just(1.0f32), -2.0f32..2.0]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn sgemm_matches_triple_loop(
        (m, k, n) in (0..24usize, 0..24usize, 0..24usize),
        (la, lb, lc) in (any_layout(), any_layout(), any_layout()),
        (alpha, beta) in (scalar(), scalar()),
        seed in any::<u64>(),
    ) {
        let mut r = Rng::new(seed);
        let (rsa, csa) = la.strides(m, k);
        let (rsb, csb) = lb.strides(k, n);
        let (rsc, csc) = lc.strides(m, n);
        let a = r.vec(la.len(m, k));
        let b = r.vec(lb.len(k, n));
        let mut c0 = r.vec(lc.len(m, n));
        if beta == 0.0 {
            // beta = 0 must ignore C entirely, NaN included.
            c0.iter_mut().for_each(|v| *v = f32::NAN);
        }
        let product = |alpha, a, b, beta| Gemm { m, k, n, alpha, a: MatRef::new(a, rsa, csa), b: MatRef::new(b, rsb, csb), beta };
        let mut want = c0.clone();
        naive::sgemm(&product(alpha, &a, &b, beta), MatMut::new(&mut want, rsc, csc));
        // Magnitude: |alpha| Σ|a||b| + |beta||c| per element.
        let (aa, ba) = (common::abs(&a), common::abs(&b));
        let mut mag = if beta == 0.0 { vec![0.0; c0.len()] } else { common::abs(&c0) };
        naive::sgemm(&product(alpha.abs(), &aa, &ba, beta.abs()), MatMut::new(&mut mag, rsc, csc));

        let mut got = c0.clone();
        sgemm(m, k, n, alpha, &a, rsa, csa, &b, rsb, csb, beta, &mut got, rsc, csc);
        let mut got_serial = c0.clone();
        product(alpha, &a, &b, beta).run_serial(MatMut::new(&mut got_serial, rsc, csc));

        // Only C's elements may change: compare element by element, slack untouched.
        for i in 0..m {
            for j in 0..n {
                let o = (i as isize * rsc + j as isize * csc) as usize;
                assert_close("sgemm", &[got[o]], &[want[o]], &[mag[o]], k + 1);
                assert_close("Gemm::run_serial", &[got_serial[o]], &[want[o]], &[mag[o]], k + 1);
            }
        }
        let touched = |o: usize| (0..m).any(|i| (0..n).any(|j| (i as isize * rsc + j as isize * csc) as usize == o));
        for o in 0..c0.len() {
            if !touched(o) {
                prop_assert!(got[o].to_bits() == c0[o].to_bits(), "sgemm wrote outside C at {o}");
            }
        }
    }
}

/// Large enough to split over tasks; the split must not change a single bit.
#[test]
fn parallel_split_is_bitwise_serial() {
    let mut r = Rng::new(5);
    let (m, k, n) = (300, 200, 150);
    let a = r.vec(m * k);
    let b = r.vec(k * n);
    let c0 = r.vec(m * n);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    let (a_t, b_t) = (
        MatRef::new(&a, k as isize, 1),
        MatRef::new(&b, 1, k as isize),
    );
    let product = Gemm {
        m,
        k,
        n,
        alpha: 0.5,
        a: a_t,
        b: b_t,
        beta: 0.25,
    };
    // Row-major C (split over rows), then column-major C (split over columns).
    for (rsc, csc) in [(n as isize, 1), (1, m as isize)] {
        let mut par = c0.clone();
        pool.install(|| {
            sgemm(
                m, k, n, 0.5, &a, k as isize, 1, &b, 1, k as isize, 0.25, &mut par, rsc, csc,
            )
        });
        let mut ser = c0.clone();
        product.run_serial(MatMut::new(&mut ser, rsc, csc));
        assert!(par == ser, "strides {rsc},{csc}");
        // And it is the right product.
        let mut want = c0.clone();
        naive::sgemm(&product, MatMut::new(&mut want, rsc, csc));
        let mag = vec![0.5 * k as f32 + 0.25; m * n]; // |a|,|b|,|c| < 1
        assert_close("split", &par, &want, &mag, k + 1);
    }
}

/// A 3×4 by 4×3 product, B row-major and dense, with A's and C's buffers and row strides
/// given: the bounds and aliasing checks below reject one of them each.
fn sgemm_3x4x3(a: &[f32], rsa: isize, c: &mut [f32], rsc: isize) {
    sgemm(3, 4, 3, 1.0, a, rsa, 1, &[0.0; 12], 3, 1, 0.0, c, rsc, 1);
}

#[test]
#[should_panic(expected = "needs 12 elements, slice has 11")]
fn short_a_panics() {
    sgemm_3x4x3(&[0.0; 11], 4, &mut [0.0; 9], 3);
}

#[test]
#[should_panic(expected = "C (3x3, strides 4,1) needs 11 elements, slice has 9")]
fn short_strided_c_panics() {
    sgemm_3x4x3(&[0.0; 12], 4, &mut [0.0; 9], 4);
}

#[test]
#[should_panic(expected = "reaches before the start")]
fn negative_stride_panics() {
    sgemm_3x4x3(&[0.0; 12], -4, &mut [0.0; 9], 3);
}

#[test]
#[should_panic(expected = "would write some elements twice")]
fn aliasing_c_panics() {
    sgemm_3x4x3(&[0.0; 12], 4, &mut [0.0; 9], 2);
}

/// A zero stride on an input broadcasts a row or column: legal, and computed right.
#[test]
fn broadcast_input() {
    let a = [1.0, 2.0, 3.0]; // one row of A repeated for all 4 rows
    let b = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0]; // 3×2 row-major
    let mut c = [0.0; 8];
    sgemm(4, 3, 2, 1.0, &a, 0, 1, &b, 2, 1, 0.0, &mut c, 2, 1);
    assert_eq!(c, [4.0, 5.0, 4.0, 5.0, 4.0, 5.0, 4.0, 5.0]);
}

/// Shapes that cross the driver's K, row and column blocks (and edge tiles in each), with a
/// transposed A, on the active microkernel path (set `LIEPOSENET_ISA` to cover the others).
#[test]
fn blocked_shapes_match_triple_loop() {
    let mut r = Rng::new(11);
    for (m, k, n, beta) in [
        (203, 389, 70, 0.0f32),
        (9, 200, 2700, 1.0),
        (50, 1030, 33, -0.5),
    ] {
        let a = r.vec(m * k);
        let b = r.vec(k * n);
        let c0 = r.vec(m * n);
        // A column-major (rsa = 1), B and C row-major.
        let mut want = c0.clone();
        let product = Gemm {
            m,
            k,
            n,
            alpha: 0.75,
            a: MatRef::new(&a, 1, m as isize),
            b: MatRef::new(&b, n as isize, 1),
            beta,
        };
        naive::sgemm(&product, MatMut::new(&mut want, n as isize, 1));
        let mut got = if beta == 0.0 {
            vec![f32::NAN; m * n]
        } else {
            c0.clone()
        };
        sgemm(
            m, k, n, 0.75, &a, 1, m as isize, &b, n as isize, 1, beta, &mut got, n as isize, 1,
        );
        let mag = vec![0.75 * k as f32 + beta.abs(); m * n];
        assert_close(&format!("{m}x{k}x{n}"), &got, &want, &mag, k + 1);
    }
}
