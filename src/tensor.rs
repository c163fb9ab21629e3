//! `Tensor`: an owned, contiguous, row-major f32 array with a shape (NCHW for images).

use std::fmt;

/// Floats at or above which [`zeroed`] clears in parallel (1 MiB).
const PAR_ZERO: usize = 1 << 18;

/// `n` zeros. Large buffers are cleared by all workers: the allocator keeps freed activation
/// blocks for reuse (see `memory`), so `calloc` must clear them, on one thread, while the
/// others wait for the convolution that will overwrite them (measured: a serial memset of
/// every forward output, ~200 MB per step at 128×171).
pub(crate) fn zeroed(n: usize) -> Vec<f32> {
    if n < PAR_ZERO {
        return vec![0.0; n];
    }
    if let Some(mut v) = big::take(n) {
        lieposenet_kernels::refill_zeros_par(&mut v, n);
        return v;
    }
    lieposenet_kernels::zeroed_par(n)
}

/// Freed tensor buffers too large for the allocator to keep (see `memory`): glibc serves blocks
/// above 32 MiB, its highest mmap threshold, with a fresh `mmap` and unmaps them on free, so
/// every training step faulted in and the kernel cleared every page of the stem's activations
/// and gradients at 128×171 and up. A few such buffers are kept here for [`zeroed`] to reuse:
/// a training step ran 1.02–1.07× faster at 256×341 and 1.02–1.11× at 128×171 in bf16 on a
/// Zen 5 EPYC (`docs/benchmarks.md`).
mod big {
    use std::sync::Mutex;

    /// Floats from which a buffer is kept (32 MiB).
    pub(super) const FLOATS: usize = 8 << 20;
    /// Buffers kept at most; the oldest goes first.
    const KEEP: usize = 8;

    static FREE: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());

    /// A kept buffer of capacity `n` to `n + n / 4` floats, the smallest such.
    pub(super) fn take(n: usize) -> Option<Vec<f32>> {
        if n < FLOATS {
            return None;
        }
        let mut free = FREE.lock().unwrap_or_else(|e| e.into_inner());
        let i = (0..free.len())
            .filter(|&i| (n..=n + n / 4).contains(&free[i].capacity()))
            .min_by_key(|&i| free[i].capacity())?;
        Some(free.remove(i))
    }

    /// Keeps `v` if it is large.
    pub(super) fn give(v: Vec<f32>) {
        if v.capacity() < FLOATS {
            return;
        }
        let mut free = FREE.lock().unwrap_or_else(|e| e.into_inner());
        if free.len() == KEEP {
            free.remove(0);
        }
        free.push(v);
    }
}

/// A contiguous f32 tensor. Images are NCHW; a matrix is `[rows, cols]`; a scalar has shape `[]`.
#[derive(Clone, PartialEq)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

impl Tensor {
    /// Wraps `data` with `shape`; errors if the element counts disagree.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Result<Tensor, String> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(format!(
                "shape {:?} holds {} elements but {} were given",
                shape,
                n,
                data.len()
            ));
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            data,
        })
    }

    /// Like [`Tensor::new`] but for callers that built `data` to match: a mismatch is a bug.
    pub fn from_vec(shape: &[usize], data: Vec<f32>) -> Tensor {
        Tensor::new(shape, data).unwrap_or_else(|e| panic!("Tensor::from_vec: {e}"))
    }

    pub fn zeros(shape: &[usize]) -> Tensor {
        Tensor {
            shape: shape.to_vec(),
            data: zeroed(shape.iter().product()),
        }
    }

    pub fn full(shape: &[usize], v: f32) -> Tensor {
        Tensor {
            shape: shape.to_vec(),
            data: vec![v; shape.iter().product()],
        }
    }

    pub fn scalar(v: f32) -> Tensor {
        Tensor {
            shape: vec![],
            data: vec![v],
        }
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn ndim(&self) -> usize {
        self.shape.len()
    }
    pub fn len(&self) -> usize {
        self.data.len()
    }
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    pub fn data(&self) -> &[f32] {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }
    pub fn into_data(mut self) -> Vec<f32> {
        std::mem::take(&mut self.data)
    }

    /// Size of dimension `i`, panicking with the shape if out of range.
    pub fn dim(&self, i: usize) -> usize {
        *self
            .shape
            .get(i)
            .unwrap_or_else(|| panic!("tensor of shape {:?} has no dimension {i}", self.shape))
    }

    /// `(n, c, h, w)` of a 4-D tensor.
    pub fn nchw(&self) -> (usize, usize, usize, usize) {
        assert_eq!(
            self.shape.len(),
            4,
            "expected an NCHW tensor, got shape {:?}",
            self.shape
        );
        (self.shape[0], self.shape[1], self.shape[2], self.shape[3])
    }

    /// Same data, new shape with the same element count.
    pub fn reshape(mut self, shape: &[usize]) -> Result<Tensor, String> {
        let n: usize = shape.iter().product();
        if n != self.data.len() {
            return Err(format!(
                "cannot reshape {:?} ({} elements) to {:?}",
                self.shape,
                self.data.len(),
                shape
            ));
        }
        self.shape = shape.to_vec();
        Ok(self)
    }

    /// Checks the shape, with a message naming `what` on mismatch.
    pub fn expect_shape(&self, shape: &[usize], what: &str) -> Result<(), String> {
        if self.shape == shape {
            Ok(())
        } else {
            Err(format!(
                "{what}: expected shape {:?}, found {:?}",
                shape, self.shape
            ))
        }
    }

    pub fn sum(&self) -> f64 {
        self.data.iter().map(|&v| v as f64).sum()
    }

    /// Largest absolute elementwise difference; shapes must agree.
    pub fn max_abs_diff(&self, other: &Tensor) -> f32 {
        assert_eq!(self.shape, other.shape, "max_abs_diff: shape mismatch");
        self.data
            .iter()
            .zip(&other.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max)
    }
}

impl Drop for Tensor {
    fn drop(&mut self) {
        if self.data.capacity() >= big::FLOATS {
            big::give(std::mem::take(&mut self.data));
        }
    }
}

impl fmt::Debug for Tensor {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let head: Vec<f32> = self.data.iter().take(8).copied().collect();
        write!(f, "Tensor{:?} {:?}", self.shape, head)?;
        if self.data.len() > 8 {
            write!(f, "…")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {

    #[test]
    fn zeroed_reuses_freed_large_buffers_as_zeros() {
        // A freed tensor above the kept size comes back from `zeroed`, cleared.
        let n = super::big::FLOATS + 1000;
        let t = Tensor::full(&[n], 3.5);
        let ptr = t.data().as_ptr();
        drop(t);
        let z = Tensor::zeros(&[n - 10]);
        assert_eq!(z.data().as_ptr(), ptr, "the freed buffer is reused");
        assert_eq!(z.len(), n - 10);
        assert!(z.data().iter().all(|&v| v == 0.0));
        drop(z);
        // A request for much less than a kept buffer's capacity allocates afresh.
        let half = super::big::FLOATS + 10;
        let big = Tensor::full(&[2 * half], 1.0);
        let ptr = big.data().as_ptr();
        drop(big);
        let small = Tensor::zeros(&[half]);
        assert_ne!(small.data().as_ptr(), ptr);
        assert!(small.data().iter().all(|&v| v == 0.0));
    }

    #[test]
    fn zeroed_is_all_zeros_on_both_sides_of_the_parallel_threshold() {
        for n in [
            0,
            1,
            super::PAR_ZERO - 1,
            super::PAR_ZERO,
            super::PAR_ZERO + 12345,
        ] {
            // Dirty the allocator's free blocks first, so a reused block would show.
            drop(vec![7.0f32; n]);
            let v = super::zeroed(n);
            assert_eq!(v.len(), n);
            assert!(v.iter().all(|&x| x.to_bits() == 0), "n = {n}");
        }
    }
    use super::*;

    #[test]
    fn shape_checks() {
        assert!(Tensor::new(&[2, 3], vec![0.0; 5]).is_err());
        let t = Tensor::new(&[2, 3], vec![1.0; 6]).unwrap();
        assert_eq!(t.dim(1), 3);
        let t = t.reshape(&[3, 2]).unwrap();
        assert_eq!(t.shape(), &[3, 2]);
        assert!(t.clone().reshape(&[4]).is_err());
        assert!(t
            .expect_shape(&[2, 3], "weight")
            .unwrap_err()
            .contains("weight"));
        assert_eq!(Tensor::scalar(2.0).len(), 1);
    }
}
