//! Portable microkernel: plain Rust on fixed-size arrays, which LLVM vectorises for the
//! baseline target (SSE2 on x86_64). The reference every SIMD path is tested against.

use super::isa::Isa;
use super::kernel::Micro;

const MR: usize = 4;
const NR: usize = 8;

pub(super) static MICRO: Micro = Micro::plain(Isa::Portable, MR, NR, tile);

/// # Safety
/// See [`super::kernel::TileFn`]: `a` holds `kc * MR`, `b` `kc * NR` floats; `c` is an `MR × NR` tile.
unsafe fn tile(kc: usize, a: *const f32, b: *const f32, c: *mut f32, rsc: usize, accumulate: bool) {
    let a = std::slice::from_raw_parts(a, kc * MR);
    let b = std::slice::from_raw_parts(b, kc * NR);
    let mut acc = [[0.0f32; NR]; MR];
    if accumulate {
        // Sums start from C, as every kernel's do (see `TileFn`).
        for (i, row) in acc.iter_mut().enumerate() {
            row.copy_from_slice(std::slice::from_raw_parts(c.add(i * rsc), NR));
        }
    }
    for (ak, bk) in a.chunks_exact(MR).zip(b.chunks_exact(NR)) {
        for i in 0..MR {
            let ai = ak[i];
            for j in 0..NR {
                acc[i][j] += ai * bk[j];
            }
        }
    }
    for (i, row) in acc.iter().enumerate() {
        std::slice::from_raw_parts_mut(c.add(i * rsc), NR).copy_from_slice(row);
    }
}
