//! Max pooling (ties, padding, NaN) and global average pooling against the naive twins,
//! hand-worked cases, and a PyTorch CPU fixture.

mod common;

use common::{assert_close, Rng};
use lieposenet_kernels::{
    global_avgpool_backward, global_avgpool_forward, maxpool2d_backward, maxpool2d_forward,
    maxpool2d_forward_values, naive, Pool2dGeom, NO_ARGMAX,
};
use proptest::prelude::*;

fn pg(n: usize, c: usize, h: usize, w: usize, k: usize, s: usize, p: usize) -> Pool2dGeom {
    Pool2dGeom {
        n,
        c,
        h,
        w,
        k,
        s,
        p,
    }
}

fn fast(g: &Pool2dGeom, x: &[f32]) -> (Vec<f32>, Vec<u32>) {
    let len = g.n * g.c * g.out_h() * g.out_w();
    let (mut y, mut a) = (vec![0.0; len], vec![0; len]);
    maxpool2d_forward(g, x, &mut y, &mut a);
    (y, a)
}

fn slow(g: &Pool2dGeom, x: &[f32]) -> (Vec<f32>, Vec<u32>) {
    let len = g.n * g.c * g.out_h() * g.out_w();
    let (mut y, mut a) = (vec![0.0; len], vec![0; len]);
    naive::maxpool2d_forward(g, x, &mut y, &mut a);
    (y, a)
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn any_pool() -> impl Strategy<Value = Pool2dGeom> {
    (
        1..=3usize,
        1..=4usize,
        1..=12usize,
        1..=12usize,
        1..=4usize,
        1..=3usize,
        0..=3usize,
    )
        .prop_map(|(n, c, h, w, k, s, p)| {
            let h = h.max(k.saturating_sub(2 * p));
            let w = w.max(k.saturating_sub(2 * p));
            pg(n, c, h, w, k, s, p)
        })
}

/// Tie-heavy values with about one NaN and one -inf in 16.
fn ties_with_specials(r: &mut Rng, len: usize, levels: u64) -> Vec<f32> {
    let mut x = r.ties(len, levels);
    for v in x.iter_mut() {
        match r.next_u64() % 16 {
            0 => *v = f32::NAN,
            1 => *v = f32::NEG_INFINITY,
            _ => {}
        }
    }
    x
}

/// Both kernels on `x`: the same maxima, bit for bit, and the same winners. Returns the fast
/// kernel's maxima and winners and the naive kernel's winners.
type Pooled = (Vec<f32>, Vec<u32>, Vec<u32>);
fn fast_matches_slow(g: &Pool2dGeom, x: &[f32]) -> Result<Pooled, TestCaseError> {
    let (yf, af) = fast(g, x);
    let (ys, as_) = slow(g, x);
    prop_assert_eq!(bits(&yf), bits(&ys));
    prop_assert_eq!(&af, &as_);
    Ok((yf, af, as_))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// ResNet's 3×3 / 2 pool on rows wide enough for the 8-output SIMD step (and its edges):
    /// the same maxima and winners as the naive kernel, on tie-heavy data with NaN and -inf.
    #[test]
    fn stem_pool_wide_rows_match_naive(
        h in 3..9usize, w in 17..70usize, p in 0..=1usize, seed in any::<u64>(), levels in 1..4u64,
    ) {
        let g = pg(2, 3, h, w, 3, 2, p);
        let x = ties_with_specials(&mut Rng::new(seed), g.n * g.c * g.h * g.w, levels);
        fast_matches_slow(&g, &x)?;
    }

    /// The values-only pool (inference) gives the argmax kernel's maxima: equal, or NaN where
    /// it is NaN, on tie-heavy data with NaN and -inf, on every geometry and on the stem's.
    #[test]
    fn maxpool_values_match_argmax_kernel(g in any_pool(), h in 3..9usize, w in 17..70usize,
                                          seed in any::<u64>(), levels in 1..4u64) {
        let mut r = Rng::new(seed);
        for g in [g, pg(2, 3, h, w, 3, 2, 1)] {
            let len = g.n * g.c * g.h * g.w;
            let x = ties_with_specials(&mut r, len, levels);
            let (want, _) = fast(&g, &x);
            let mut got = vec![0.5; want.len()];
            maxpool2d_forward_values(&g, &x, &mut got);
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                prop_assert!(a == b || (a.is_nan() && b.is_nan()), "{:?} at {}: {} vs {}", g, i, a, b);
            }
        }
    }

    /// Same maxima and the same winners, bit for bit, on tie-heavy data with NaN and -inf.
    #[test]
    fn maxpool_matches_naive(g in any_pool(), seed in any::<u64>(), levels in 1..4u64) {
        let mut r = Rng::new(seed);
        let len = g.n * g.c * g.h * g.w;
        let x = ties_with_specials(&mut r, len, levels);
        let (yf, af, as_) = fast_matches_slow(&g, &x)?;

        let dy = r.vec(yf.len());
        let mut dxf = vec![f32::NAN; len];
        let mut dxs = vec![0.0; len];
        maxpool2d_backward(&g, &dy, &af, &mut dxf);
        naive::maxpool2d_backward(&g, &dy, &as_, &mut dxs);
        let mut mag = vec![0.0; len];
        naive::maxpool2d_backward(&g, &common::abs(&dy), &as_, &mut mag);
        // A pixel is in at most ceil(k/s)^2 windows.
        assert_close("maxpool backward", &dxf, &dxs, &mag, g.k.div_ceil(g.s).pow(2));
    }

    #[test]
    fn global_avgpool_matches_naive(n in 0..4usize, c in 0..5usize, hw in 1..100usize, seed in any::<u64>()) {
        let mut r = Rng::new(seed);
        let x = r.vec(n * c * hw);
        let (mut yf, mut ys) = (vec![0.0; n * c], vec![0.0; n * c]);
        global_avgpool_forward(n, c, hw, &x, &mut yf);
        naive::global_avgpool_forward(n, c, hw, &x, &mut ys);
        let mut mag = vec![0.0; n * c];
        naive::global_avgpool_forward(n, c, hw, &common::abs(&x), &mut mag);
        assert_close("avgpool forward", &yf, &ys, &mag, hw + 1);

        let dy = r.vec(n * c);
        let (mut dxf, mut dxs) = (vec![f32::NAN; n * c * hw], vec![0.0; n * c * hw]);
        global_avgpool_backward(n, c, hw, &dy, &mut dxf);
        naive::global_avgpool_backward(n, c, hw, &dy, &mut dxs);
        assert_close("avgpool backward", &dxf, &dxs, &common::abs(&dxs), 2);
    }
}

/// All-equal windows: the first pixel of each window (row-major) wins; with padding, the
/// first in-image pixel.
#[test]
fn ties_pick_first_in_row_major_order() {
    let g = pg(1, 1, 4, 4, 3, 2, 1);
    let (y, a) = fast(&g, &[1.0; 16]);
    assert_eq!(y, [1.0; 4]);
    // Windows start at (-1,-1), (-1,1), (1,-1), (1,1): first in-image pixels 0, 1, 4, 5.
    assert_eq!(a, [0, 1, 4, 5]);

    // A later equal value does not displace an earlier one; a strictly greater one does.
    let g = pg(1, 1, 2, 3, 2, 1, 0);
    let x = [5.0, 2.0, 5.0, 5.0, 7.0, 7.0];
    let (y, a) = fast(&g, &x);
    assert_eq!(y, [7.0, 7.0]);
    assert_eq!(a, [4, 4]); // (1,1) wins both windows; the tie at (1,2) comes later
}

#[test]
fn padding_is_minus_infinity_and_never_wins() {
    // All-negative image: a zero padding would win; -inf padding must not.
    let g = pg(1, 1, 2, 2, 3, 1, 1);
    let x = [-4.0, -3.0, -2.0, -1.0];
    let (y, a) = fast(&g, &x);
    assert_eq!(y, [-1.0; 4]);
    assert_eq!(a, [3; 4]);
    // An all -inf window keeps the index of its first in-image pixel (as PyTorch).
    let g = pg(1, 1, 3, 3, 2, 2, 1);
    let (y, a) = fast(&g, &[f32::NEG_INFINITY; 9]);
    assert_eq!(y, [f32::NEG_INFINITY; 4]);
    assert_eq!(a, [0, 1, 3, 4]);
}

#[test]
fn nan_wins_and_the_last_nan_is_recorded() {
    let g = pg(1, 1, 3, 3, 3, 1, 0);
    let nan = f32::NAN;
    let x = [1.0, nan, 2.0, nan, 5.0, 0.0, 3.0, 3.0, 3.0];
    let (y, a) = fast(&g, &x);
    assert!(y[0].is_nan());
    assert_eq!(a, [3]); // PyTorch 2.x CPU gives index 3 here as well
}

/// Padding at least the kernel size leaves windows wholly outside the image.
#[test]
fn windows_wholly_in_padding() {
    let g = pg(1, 1, 2, 2, 1, 1, 1);
    let (y, a) = fast(&g, &[1.0, 2.0, 3.0, 4.0]);
    let ninf = f32::NEG_INFINITY;
    #[rustfmt::skip]
    let y_want = [ninf, ninf, ninf, ninf,
                  ninf, 1.0, 2.0, ninf,
                  ninf, 3.0, 4.0, ninf,
                  ninf, ninf, ninf, ninf];
    assert_eq!(y, y_want);
    assert_eq!(a.iter().filter(|&&v| v == NO_ARGMAX).count(), 12);
    let mut dx = [f32::NAN; 4];
    maxpool2d_backward(&g, &[1.0; 16], &a, &mut dx);
    assert_eq!(dx, [1.0; 4]);
}

#[test]
fn backward_adds_overlapping_windows() {
    // 3×3/1 on 3×4: both windows contain the 9 at (1,1), so its gradient is the sum.
    let g = pg(1, 1, 3, 4, 3, 1, 0);
    let x = [0.0, 1.0, 2.0, 0.0, 3.0, 9.0, 4.0, 0.0, 5.0, 6.0, 7.0, 8.0];
    let (y, a) = fast(&g, &x);
    assert_eq!(y, [9.0, 9.0]);
    assert_eq!(a, [5, 5]);
    let mut dx = [f32::NAN; 12];
    maxpool2d_backward(&g, &[1.5, 2.0], &a, &mut dx);
    let mut want = [0.0; 12];
    want[5] = 3.5;
    assert_eq!(dx, want);
}

#[test]
fn global_avgpool_hand() {
    let x = [1.0, 2.0, 3.0, 6.0, -1.0, 1.0]; // n=1, c=2, hw=3
    let mut y = [0.0; 2];
    global_avgpool_forward(1, 2, 3, &x, &mut y);
    assert_eq!(y, [2.0, 2.0]);
    let mut dx = [0.0; 6];
    global_avgpool_backward(1, 2, 3, &[3.0, -6.0], &mut dx);
    assert_eq!(dx, [1.0, 1.0, 1.0, -2.0, -2.0, -2.0]);
}

/// Parity with PyTorch's CPU max_pool2d: values, indices and gradients, bit for bit.
/// Fixture from `kernels/tests/fixtures/gen_maxpool_torch.py`.
#[test]
fn maxpool_matches_pytorch_fixture() {
    let text = include_str!("fixtures/maxpool_torch.txt");
    let mut lines = text.lines();
    let mut cases = 0;
    let mut nan_outputs = 0;
    let floats = |l: &str, tag: &str| -> Vec<f32> {
        let rest = l
            .strip_prefix(tag)
            .unwrap_or_else(|| panic!("expected {tag}"));
        rest.split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect()
    };
    while let Some(head) = lines.next() {
        let d: Vec<usize> = head
            .strip_prefix("case ")
            .expect("case line")
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        let g = pg(d[0], d[1], d[2], d[3], d[4], d[5], d[6]);
        let x = floats(lines.next().unwrap(), "x ");
        let y_want = floats(lines.next().unwrap(), "y ");
        let a_want: Vec<u32> = lines.next().unwrap()["argmax ".len()..]
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        let dy = floats(lines.next().unwrap(), "dy ");
        let dx_want = floats(lines.next().unwrap(), "dx ");

        let (y, a) = fast(&g, &x);
        assert_eq!(bits(&y), bits(&y_want), "{g:?}");
        assert_eq!(a, a_want, "{g:?}");
        nan_outputs += y.iter().filter(|v| v.is_nan()).count();
        let mut dx = vec![f32::NAN; x.len()];
        maxpool2d_backward(&g, &dy, &a, &mut dx);
        assert_eq!(bits(&dx), bits(&dx_want), "{g:?}");
        cases += 1;
    }
    assert_eq!(cases, 7);
    assert!(nan_outputs > 0, "the fixture should exercise NaN windows");
}
