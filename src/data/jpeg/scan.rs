//! One scan's entropy-coded data: MCUs in raster order, each block decoded straight into its
//! component's output plane through the block table (`scaled_idct`).

use super::huffman::{extend, fields, BitReader, HuffTable, EOB, FAST_BITS};
use super::markers::{corrupt, Res};
use super::scaled_idct::Plane;

/// A component as one scan codes it.
pub(crate) struct ScanPart<'a> {
    pub dc: &'a HuffTable,
    pub ac: &'a HuffTable,
    /// `64 · nx · ny` block-table entries (zigzag-major).
    pub table: &'a [f32],
    /// Blocks per MCU across and down (1 × 1 in a one-component scan).
    pub h: usize,
    pub v: usize,
    /// Index of the component's plane.
    pub plane: usize,
}

/// Where the scan's blocks are: MCUs across and down, and the restart interval (0: none).
pub(crate) struct ScanGeom {
    pub mcus_x: usize,
    pub mcus_y: usize,
    pub restart: usize,
}

/// The next coefficient from the table `t`: (zero run, value, entry). Everything but the
/// buffer shift works beside the critical path (lookup → length → shift).
#[inline(always)]
fn next_coef(br: &mut BitReader, t: &HuffTable) -> Res<(usize, i32, u32)> {
    br.ensure();
    let mut e = t.fast[br.peek(FAST_BITS) as usize];
    if e == 0 {
        e = t.decode_slow(br.peek(16))?;
    }
    let (cl, s, run, _) = fields(e);
    let v = extend(br.peek_after(cl, s) as i32, s);
    br.consume_entry(e);
    Ok((run, v, e))
}

/// Decodes one block's coefficients into `NN` outputs. `pred` is the component's DC predictor.
#[inline(always)]
fn decode_block<const NN: usize>(
    br: &mut BitReader,
    dc: &HuffTable,
    ac: &HuffTable,
    pred: &mut i32,
    b: &[[f32; NN]; 64],
) -> Res<[f32; NN]> {
    let (_, diff, _) = next_coef(br, dc)?;
    // Wrapping: a hostile stream may push the predictor anywhere; the value only scales B.
    *pred = pred.wrapping_add(diff);
    let dcv = *pred as f32;
    let mut acc = [0f32; NN];
    for (a, &w) in acc.iter_mut().zip(&b[0]) {
        *a = dcv * w;
    }
    let mut k = 1usize;
    while k < 64 {
        let (run, v, e) = next_coef(br, ac)?;
        k += run;
        if k > 63 {
            if e & EOB != 0 {
                break;
            }
            return corrupt(format!(
                "a zero run passes the block's last coefficient near byte {}",
                br.pos
            ));
        }
        // One output per block (1/8 scale) needs only the DC: the AC terms average to zero.
        if NN > 1 {
            let vf = v as f32;
            for (a, &w) in acc.iter_mut().zip(&b[k]) {
                *a += vf * w;
            }
        }
        k += 1;
    }
    Ok(acc)
}

/// One block of the part `p` at block position `(bx, by)` of its plane.
#[inline(always)]
fn block_into<const NN: usize>(
    br: &mut BitReader,
    p: &ScanPart,
    pred: &mut i32,
    plane: &mut Plane,
    bx: usize,
    by: usize,
) -> Res<()> {
    let (rows, _) = p.table.as_chunks::<NN>();
    let b: &[[f32; NN]; 64] = rows.try_into().expect("a block table has 64 rows");
    let acc = decode_block::<NN>(br, p.dc, p.ac, pred, b)?;
    plane.store(&acc, bx, by);
    Ok(())
}

crate::simd::simd_fn!(
    /// Decodes a scan from `br` into `planes`. Compiled for AVX2 + FMA where the kernels run
    /// there (the block-table multiply-adds widen to 8 lanes); no FMA contraction, so both
    /// copies give the same bits.
    fn decode_scan(
        br: &mut BitReader,
        parts: &[ScanPart],
        geom: &ScanGeom,
        planes: &mut [Plane],
    ) -> Res<()> => decode_scan_body
);

pub(crate) fn run_scan(
    br: &mut BitReader,
    parts: &[ScanPart],
    geom: &ScanGeom,
    planes: &mut [Plane],
) -> Res<()> {
    decode_scan(br, parts, geom, planes)
}

#[inline(always)]
fn decode_scan_body(
    reader: &mut BitReader,
    parts: &[ScanPart],
    geom: &ScanGeom,
    planes: &mut [Plane],
) -> Res<()> {
    // A local copy: its address never escapes, so its fields live in registers.
    let mut local = *reader;
    let r = scan_mcus(&mut local, parts, geom, planes);
    *reader = local;
    r
}

#[inline(always)]
fn scan_mcus(
    br: &mut BitReader,
    parts: &[ScanPart],
    geom: &ScanGeom,
    planes: &mut [Plane],
) -> Res<()> {
    let mut preds = [0i32; 4];
    let (mut left, mut next_rst) = (geom.restart, 0u8);
    for my in 0..geom.mcus_y {
        for mx in 0..geom.mcus_x {
            if geom.restart > 0 {
                if left == 0 {
                    br.restart(next_rst)?;
                    next_rst = (next_rst + 1) & 7;
                    preds = [0; 4];
                    left = geom.restart;
                }
                left -= 1;
            }
            for (ci, p) in parts.iter().enumerate() {
                let plane = &mut planes[p.plane];
                let nn = plane.nx * plane.ny;
                for by in my * p.v..(my + 1) * p.v {
                    for bx in mx * p.h..(mx + 1) * p.h {
                        let pred = &mut preds[ci];
                        match nn {
                            1 => block_into::<1>(br, p, pred, plane, bx, by)?,
                            2 => block_into::<2>(br, p, pred, plane, bx, by)?,
                            4 => block_into::<4>(br, p, pred, plane, bx, by)?,
                            8 => block_into::<8>(br, p, pred, plane, bx, by)?,
                            16 => block_into::<16>(br, p, pred, plane, bx, by)?,
                            32 => block_into::<32>(br, p, pred, plane, bx, by)?,
                            _ => block_into::<64>(br, p, pred, plane, bx, by)?,
                        }
                    }
                }
            }
        }
        // Checked once per MCU row: a stream cut short fails after at most a row of padding.
        if br.overran() {
            return corrupt(format!(
                "entropy data ends early, in MCU row {} of {}",
                my + 1,
                geom.mcus_y
            ));
        }
    }
    Ok(())
}
