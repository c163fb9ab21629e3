//! The packed panels the microkernels read: 32-bit pairs of bf16, K element `2p` in the
//! high half (the instruction uses it first) and `2p + 1` in the low half.

/// Rows of A per microkernel tile.
pub(super) const MR: usize = 8;
/// Columns of B per microkernel tile (two 16-lane vectors).
pub(super) const NR: usize = 32;
/// Output pixels per call of the implicit GEMM's kernel by pixels (`super::PixelsFn`).
pub(super) const PIX_MR: usize = 6;

/// A microkernel: `tile[MR × NR] += A_panel · B_panel` over `kp` K-pairs, where the A panel
/// holds `kp × MR` pairs and the B panel `kp × NR` (both from the packers below).
pub(super) type TileFn = fn(kp: usize, a: &[u32], b: &[u32], tile: &mut [f32; MR * NR]);

/// The pair word for K elements `2p` (high half, used first) and `2p + 1` (low half).
#[inline]
fn pair(hi: u16, lo: u16) -> u32 {
    ((hi as u32) << 16) | lo as u32
}

/// The bf16 −0 that pads B's odd K: `+0 × −0 = −0`, and `acc + −0 = acc` for every acc,
/// where a +0 product would turn a −0 accumulator into +0.
const PAD_B: u16 = 0x8000;

/// A into panels of `MR` rows: panel, then K-pair, then row; missing rows are zero.
pub(super) fn pack_a(m: usize, k: usize, a: &[u16]) -> Vec<u32> {
    let kp = k.div_ceil(2);
    let mut out = vec![0u32; m.div_ceil(MR) * kp * MR];
    for (ip, panel) in out.chunks_exact_mut(kp * MR).enumerate() {
        for r in 0..MR.min(m - ip * MR) {
            let row = &a[(ip * MR + r) * k..][..k];
            for p in 0..kp {
                let lo = row.get(2 * p + 1).copied().unwrap_or(0);
                panel[p * MR + r] = pair(row[2 * p], lo);
            }
        }
    }
    out
}

/// B into panels of `NR` columns: panel, then K-pair, then column; missing columns are zero.
pub(super) fn pack_b(k: usize, n: usize, b: &[u16]) -> Vec<u32> {
    let kp = k.div_ceil(2);
    let mut out = vec![0u32; n.div_ceil(NR) * kp * NR];
    for (jp, panel) in out.chunks_exact_mut(kp * NR).enumerate() {
        let (j0, cols) = (jp * NR, NR.min(n - jp * NR));
        for p in 0..kp {
            let hi = &b[2 * p * n + j0..][..cols];
            let lo = (2 * p + 1 < k).then(|| &b[(2 * p + 1) * n + j0..][..cols]);
            for (j, d) in panel[p * NR..][..cols].iter_mut().enumerate() {
                *d = pair(hi[j], lo.map_or(PAD_B, |l| l[j]));
            }
        }
    }
    out
}
