//! Helpers shared by the kernel tests: a tiny deterministic RNG and tolerance checks.
#![allow(dead_code)]

/// xorshift64*: fast, reproducible test data from a seed.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [-1, 1).
    pub fn unit(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    pub fn vec(&mut self, len: usize) -> Vec<f32> {
        (0..len).map(|_| self.unit()).collect()
    }

    /// Values from a small set, so that windows contain many exact ties.
    pub fn ties(&mut self, len: usize, levels: u64) -> Vec<f32> {
        (0..len)
            .map(|_| (self.next_u64() % levels) as f32 - (levels / 2) as f32)
            .collect()
    }
}

pub fn abs(v: &[f32]) -> Vec<f32> {
    v.iter().map(|x| x.abs()).collect()
}

/// Asserts `|got - want| <= terms * EPSILON * mag + tiny` elementwise, where `mag` is the
/// sum of absolute values of the products behind each element (the reference kernel run on
/// absolute inputs) and `terms` the length of the longest such sum. That is the classical
/// worst-case bound for an f32 sum of `terms` products in any order, so it never flakes,
/// while an indexing bug gives an error of order `mag` itself.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], mag: &[f32], terms: usize) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let k = (terms as f32 + 2.0) * f32::EPSILON;
    for (i, ((g, w), m)) in got.iter().zip(want).zip(mag).enumerate() {
        let tol = k * m + 1e-30;
        assert!(
            (g - w).abs() <= tol,
            "{what}[{i}]: got {g}, want {w}, |diff| {} > tol {tol}",
            (g - w).abs()
        );
    }
}

/// f64 inner product.
pub fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
}
