//! Huffman tables with a one-lookup fast path, and the bit reader over entropy-coded data.
//!
//! A lookup on the next [`FAST_BITS`] bits gives the code's length, its symbol (run and value
//! size) and the total length with the value's extra bits, so a typical coefficient costs one
//! table load, one shift of the bit buffer and a few branch-free operations beside it that
//! extract the value. Longer codes take a canonical-code walk (lengths `FAST_BITS + 1 ..= 16`).

use super::markers::{corrupt, HuffSpec, Res};

/// Lookahead bits of the fast table: 2048 entries of 4 bytes per table. Codes longer than
/// eleven bits are rare in real tables; on the noise frames of the benchmark ten and twelve
/// bits were no faster (twelve 3 % slower: four 8 KiB tables crowd L1).
pub(crate) const FAST_BITS: u32 = 11;

/// Fast entry: bits 0..6 code + extra bits (the low bits, so that a shift by the entry itself
/// consumes them: x86 masks the count, one operation less on the critical path), 8..13 code
/// length, 16..20 value size, 20..26 zero run (63 for an end of block, which sends the
/// coefficient index past the block), `EOB`. Zero: the code is longer than `FAST_BITS` (or
/// invalid).
pub(crate) const EOB: u32 = 1 << 26;

/// The entry of a code of length `l` for `sym`; `dc`: the symbol is a bare value size; else a
/// (run, size) pair where size 0 is an end of block unless the run is 15 (sixteen zeros), as in
/// libjpeg.
#[inline]
pub(crate) fn entry(l: u32, sym: u8, dc: bool) -> u32 {
    let (run, size) = if dc {
        (0, sym as u32 & 15)
    } else {
        ((sym >> 4) as u32, (sym & 15) as u32)
    };
    if !dc && size == 0 && run != 15 {
        return l | (l << 8) | (63 << 20) | EOB;
    }
    (l + size) | (l << 8) | (size << 16) | (run << 20)
}

/// Fields of an entry: code length, value size, zero run, bits consumed.
#[inline(always)]
pub(crate) fn fields(e: u32) -> (u32, u32, usize, u32) {
    (
        (e >> 8) & 31,
        (e >> 16) & 15,
        ((e >> 20) & 63) as usize,
        e & 63,
    )
}

pub(crate) struct HuffTable {
    pub fast: Box<[u32; 1 << FAST_BITS]>,
    /// Per code length: first canonical code, one past the last, and the index of its first
    /// symbol.
    first: [u32; 17],
    end: [u32; 17],
    offset: [u32; 17],
    symbols: [u8; 256],
    dc: bool,
}

/// The signed value of `s` extra bits `v` (JPEG's EXTEND): a leading 0 bit means negative.
#[inline(always)]
pub(crate) fn extend(v: i32, s: u32) -> i32 {
    if v < (1 << s) >> 1 {
        v - (1 << s) + 1
    } else {
        v
    }
}

impl HuffTable {
    /// Builds a table; `dc`: symbols are value sizes (at most 15).
    pub fn build(spec: &HuffSpec, dc: bool) -> Res<HuffTable> {
        let mut t = HuffTable {
            fast: Box::new([0; 1 << FAST_BITS]),
            first: [0; 17],
            end: [0; 17],
            offset: [0; 17],
            symbols: [0; 256],
            dc,
        };
        t.symbols[..spec.symbols.len()].copy_from_slice(&spec.symbols);
        if dc {
            if let Some(&s) = spec.symbols.iter().find(|&&s| s > 15) {
                return corrupt(format!("DC Huffman table holds value size {s}"));
            }
        }
        let (mut code, mut idx) = (0u32, 0usize);
        for l in 1..=16u32 {
            let n = spec.counts[l as usize - 1] as u32;
            t.first[l as usize] = code;
            t.offset[l as usize] = idx as u32;
            if code + n > 1 << l {
                return corrupt("Huffman table has more codes than its lengths allow");
            }
            for _ in 0..n {
                if l <= FAST_BITS {
                    let shift = FAST_BITS - l;
                    let e = entry(l, spec.symbols[idx], dc);
                    let slots = (code << shift) as usize..((code + 1) << shift) as usize;
                    t.fast[slots].fill(e);
                }
                code += 1;
                idx += 1;
            }
            t.end[l as usize] = code;
            code <<= 1;
        }
        Ok(t)
    }

    /// The entry of a code longer than `FAST_BITS`, from the next 16 bits `p`. Takes and
    /// returns plain values so that the caller's bit buffer stays in registers.
    #[cold]
    #[inline(never)]
    pub fn decode_slow(&self, p: u32) -> Res<u32> {
        for l in FAST_BITS + 1..=16 {
            let c = p >> (16 - l);
            if c < self.end[l as usize] {
                let i = c.wrapping_sub(self.first[l as usize]) + self.offset[l as usize];
                if let Some(&s) = self.symbols.get(i as usize) {
                    return Ok(entry(l, s, self.dc));
                }
                break;
            }
        }
        corrupt(format!("invalid Huffman code {p:016b}"))
    }
}

/// Has any byte of `w` all bits set? (A zero byte of `!w`.)
#[inline(always)]
fn has_ff(w: u64) -> bool {
    let v = !w;
    (v.wrapping_sub(0x0101_0101_0101_0101) & w & 0x8080_8080_8080_8080) != 0
}

/// Bits of one entropy-coded segment, MSB first. Stuffed `0xFF 0x00` pairs read as `0xFF`; at a
/// marker or the end of the data it supplies zero bits and counts them, so a stream that ends
/// early is caught by [`BitReader::overran`] instead of being read past. `Copy`, so that the
/// scan loop works on a local copy the compiler keeps in registers (the cold paths take and
/// return plain values, never a reference to it).
#[derive(Clone, Copy)]
pub(crate) struct BitReader<'a> {
    data: &'a [u8],
    /// Next byte to load.
    pub pos: usize,
    buf: u64,
    bits: u32,
    /// Zero bits supplied past the segment's end.
    pad: u32,
}

impl<'a> BitReader<'a> {
    pub fn new(data: &'a [u8], pos: usize) -> Self {
        BitReader {
            data,
            pos,
            buf: 0,
            bits: 0,
            pad: 0,
        }
    }

    /// At least 32 bits in the buffer: enough for one code (16) and its extra bits (15).
    #[inline(always)]
    pub fn ensure(&mut self) {
        if self.bits < 32 {
            self.refill();
        }
    }

    #[inline(always)]
    fn refill(&mut self) {
        // Fast path: eight bytes with no 0xFF among them go in whole bytes at a time.
        if self.pad == 0 {
            if let Some(w) = self.data.get(self.pos..self.pos + 8) {
                let w = u64::from_be_bytes(w.try_into().expect("8 bytes"));
                if !has_ff(w) {
                    let n = (63 - self.bits) >> 3;
                    let keep = w & !(u64::MAX >> (8 * n));
                    self.buf |= keep >> self.bits;
                    self.bits += 8 * n;
                    self.pos += n as usize;
                    return;
                }
            }
        }
        self.refill_slow();
    }

    #[inline(always)]
    fn refill_slow(&mut self) {
        (self.pos, self.buf, self.bits, self.pad) =
            refill_bytes(self.data, self.pos, self.buf, self.bits, self.pad);
    }

    /// The next `n` bits (1 ≤ n ≤ 32) without consuming them.
    #[inline(always)]
    pub fn peek(&self, n: u32) -> u32 {
        (self.buf >> (64 - n)) as u32
    }

    /// The `s` (0..=15) bits after the next `cl` (as an unsigned number; 0 for `s = 0`).
    #[inline(always)]
    pub fn peek_after(&self, cl: u32, s: u32) -> u32 {
        (((self.buf << cl) >> 1) >> (63 - s)) as u32
    }

    /// Consumes the bits of fast entry `e` (its low six bits): the shift takes `e` as its count
    /// unmasked, since the instruction masks it anyway.
    #[inline(always)]
    pub fn consume_entry(&mut self, e: u32) {
        self.buf = self.buf.wrapping_shl(e);
        self.bits -= e & 63;
    }

    /// Did decoding consume bits past the end of the segment?
    #[inline(always)]
    pub fn overran(&self) -> bool {
        self.bits < self.pad
    }

    /// At a restart interval's end: drop the buffered bits and step over the expected `RSTn`
    /// (bytes before it are skipped, as libjpeg does).
    #[inline(always)]
    pub fn restart(&mut self, n: u8) -> Res<()> {
        if self.overran() {
            return corrupt(format!(
                "entropy data ends early before restart marker {n} (byte {})",
                self.pos
            ));
        }
        self.pos = after_restart(self.data, self.pos, n)?;
        self.buf = 0;
        self.bits = 0;
        self.pad = 0;
        Ok(())
    }
}

/// The slow refill, on plain values (a reference to the reader would pin it to memory): byte by
/// byte, unstuffing `0xFF 0x00`, zeros from a marker or the end on.
#[cold]
#[inline(never)]
fn refill_bytes(
    data: &[u8],
    mut pos: usize,
    mut buf: u64,
    mut bits: u32,
    mut pad: u32,
) -> (usize, u64, u32, u32) {
    while bits <= 56 {
        let b = if pad > 0 {
            None
        } else {
            match data.get(pos) {
                Some(0xFF) => match data.get(pos + 1) {
                    Some(0x00) => {
                        pos += 2;
                        Some(0xFF)
                    }
                    _ => None, // a marker, fill before one, or the end
                },
                Some(&b) => {
                    pos += 1;
                    Some(b)
                }
                None => None,
            }
        };
        match b {
            Some(b) => buf |= (b as u64) << (56 - bits),
            None => pad += 8,
        }
        bits += 8;
    }
    (pos, buf, bits, pad)
}

/// Where the data go on after restart marker `n`, searched from `pos`.
#[cold]
#[inline(never)]
fn after_restart(d: &[u8], mut pos: usize, n: u8) -> Res<usize> {
    while pos + 1 < d.len() {
        if d[pos] != 0xFF {
            pos += 1;
            continue;
        }
        match d[pos + 1] {
            0x00 => pos += 2,
            0xFF => pos += 1,
            m if m == 0xD0 + n => return Ok(pos + 2),
            m => {
                return corrupt(format!(
                    "expected restart marker {n}, found marker {m:#04x} at byte {pos}"
                ))
            }
        }
    }
    corrupt(format!("the file ends before restart marker {n}"))
}
