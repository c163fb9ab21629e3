//! Allocator settings for the training process and the kernels' benches (glibc only; elsewhere
//! a no-op). The benches apply them too, so that a kernel that allocates its scratch per call
//! is timed as the trainer runs it, without the page faults of a fresh `mmap` per call.
//!
//! A training step frees and re-allocates the same large activation and gradient buffers every
//! step. By default glibc serves blocks above a (dynamic) threshold with fresh `mmap`s and
//! returns them on free, so every step faults every page of every such buffer in again and the
//! kernel zeroes it. Raising the mmap threshold to its maximum (32 MiB) and never trimming the
//! heap keeps freed blocks for reuse; one arena keeps the rayon workers' buffers in the same
//! pool. Blocks above 32 MiB (the stem's activations at 128×171 and up) still come from mmap.

#[cfg(all(target_os = "linux", target_env = "gnu"))]
extern "C" {
    fn mallopt(param: i32, value: i32) -> i32;
}

/// Applies the settings; returns whether the C library took all of them.
pub fn tune_allocator() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // From glibc's <malloc.h>.
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        const M_ARENA_MAX: i32 = -8;
        // SAFETY: mallopt only changes allocator parameters; it is called before any thread
        // of ours exists (the start of main).
        unsafe {
            mallopt(M_MMAP_THRESHOLD, 32 << 20) == 1
                && mallopt(M_TRIM_THRESHOLD, i32::MAX) == 1
                && mallopt(M_ARENA_MAX, 1) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_every_setting() {
        assert!(super::tune_allocator());
        // Allocation still works after the change, large and small.
        let big = vec![1u8; 40 << 20];
        let small = vec![2u8; 1 << 20];
        assert_eq!(big[big.len() - 1] as usize + small[0] as usize, 3);
    }
}
