//! What the parallel kernels share: a pointer that may cross threads, and a parallel zeroing.

/// A `*mut f32` that may cross threads. Used only where tasks write provably disjoint
/// elements of one output buffer that no set of `&mut` slices can describe (strided blocks,
/// packed panels): every dereference is on elements one task owns, see each use.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: the pointer is only dereferenced on disjoint elements, see each use.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    // A method (not field access) so closures capture the whole Sync wrapper.
    #[inline(always)]
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// `n` zeros, cleared by all rayon workers (large buffers: a serial memset of a reused
/// allocator block keeps the other cores waiting).
pub fn zeroed_par(n: usize) -> Vec<f32> {
    let mut v: Vec<f32> = Vec::with_capacity(n);
    refill_zeros_par(&mut v, n);
    v
}

/// Makes `v` `n` zeros in its own allocation (growing it only if its capacity is short),
/// cleared by all rayon workers as in [`zeroed_par`].
pub fn refill_zeros_par(v: &mut Vec<f32>, n: usize) {
    use rayon::prelude::*;
    v.clear();
    v.reserve(n);
    v.spare_capacity_mut()[..n]
        .par_chunks_mut(1 << 16)
        .for_each(|c| c.iter_mut().for_each(|e| _ = e.write(0.0)));
    // SAFETY: all n elements were initialised just above (capacity ≥ n after `reserve`).
    unsafe { v.set_len(n) };
}

thread_local! {
    /// The buffers of the last [`TaskBufs`] dropped on this thread.
    static TASK_BUFS: std::cell::Cell<[Vec<f32>; 2]> = const {
        std::cell::Cell::new([Vec::new(), Vec::new()])
    };
}

/// Two scratch buffers for the tasks of a rayon `for_each_init`, kept per thread between
/// calls. Rayon runs the init once per split of the work, not once per thread, so fresh
/// `Vec`s there were allocated and zero-filled again for every split: in the Winograd
/// forward that zeroing alone took 1.7 % of a bf16 training step (`perf`, 128×171), and
/// reusing the buffers made ResNet34's Winograd forwards 1.03–1.09× faster (the two alternated
/// call by call in one process, Zen 5).
pub(crate) struct TaskBufs(pub(crate) [Vec<f32>; 2]);

impl TaskBufs {
    /// This thread's buffers (empty ones if another task holds them).
    pub(crate) fn take() -> TaskBufs {
        TaskBufs(TASK_BUFS.with(|c| c.take()))
    }
}

impl Drop for TaskBufs {
    fn drop(&mut self) {
        let bufs = std::mem::take(&mut self.0);
        TASK_BUFS.with(|c| c.set(bufs));
    }
}

/// The first `n` floats of `v`, grown with zeros where it is shorter; the rest keeps whatever
/// an earlier task left there, so callers must write every element they read.
pub(crate) fn first_n(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if v.len() < n {
        v.resize(n, 0.0);
    }
    &mut v[..n]
}
