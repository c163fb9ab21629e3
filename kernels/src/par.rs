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
    use rayon::prelude::*;
    v.spare_capacity_mut()[..n]
        .par_chunks_mut(1 << 16)
        .for_each(|c| c.iter_mut().for_each(|e| _ = e.write(0.0)));
    // SAFETY: all n elements were initialised just above.
    unsafe { v.set_len(n) };
    v
}
