//! The marker segments the decoder reads: frame header (SOF0/SOF1), quantisation and Huffman
//! tables, restart interval, scan header, Adobe APP14; everything else is skipped by length.

/// Why a decode stopped: the file is outside what this decoder handles (the caller falls back to
/// a full decoder), or it is broken.
#[derive(Debug)]
pub(crate) enum Fail {
    NotApplicable(String),
    Corrupt(String),
}

pub(crate) type Res<T> = Result<T, Fail>;

pub(crate) fn corrupt<T>(msg: impl Into<String>) -> Res<T> {
    Err(Fail::Corrupt(msg.into()))
}

pub(crate) fn not_applicable<T>(msg: impl Into<String>) -> Res<T> {
    Err(Fail::NotApplicable(msg.into()))
}

/// One component of the frame header.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Component {
    pub id: u8,
    /// Sampling factors (blocks per MCU across and down in an interleaved scan).
    pub h: usize,
    pub v: usize,
    /// Quantisation table selector.
    pub tq: usize,
}

#[derive(Clone, Debug)]
pub(crate) struct Frame {
    pub width: usize,
    pub height: usize,
    pub comps: Vec<Component>,
}

/// One component of a scan header: index into `Frame::comps`, DC and AC table selectors.
#[derive(Clone, Copy, Debug)]
pub(crate) struct ScanComp {
    pub comp: usize,
    pub td: usize,
    pub ta: usize,
}

/// A Huffman table as DHT stores it: code counts per length 1..=16 and the symbols in order.
pub(crate) struct HuffSpec {
    pub class: u8,
    pub id: usize,
    pub counts: [u8; 16],
    pub symbols: Vec<u8>,
}

/// Reads markers and segments from the byte stream; `pos` is the next unread byte.
pub(crate) struct Reader<'a> {
    pub data: &'a [u8],
    pub pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Reader { data, pos: 0 }
    }

    pub fn expect_soi(&mut self) -> Res<()> {
        if self.data.len() < 2 || self.data[0] != 0xFF || self.data[1] != 0xD8 {
            return corrupt("no JPEG start-of-image marker");
        }
        self.pos = 2;
        Ok(())
    }

    /// The next marker code, or `None` at the end of the data. Bytes before it that are no
    /// marker (stuffed entropy bytes, padding) are skipped, as libjpeg does with a warning.
    pub fn next_marker(&mut self) -> Option<u8> {
        let d = self.data;
        while self.pos + 1 < d.len() {
            if d[self.pos] == 0xFF {
                let m = d[self.pos + 1];
                if m != 0x00 && m != 0xFF {
                    self.pos += 2;
                    return Some(m);
                }
                // 0xFF 0xFF is fill before a marker; 0xFF 0x00 a stuffed byte.
                self.pos += if m == 0xFF { 1 } else { 2 };
            } else {
                self.pos += 1;
            }
        }
        self.pos = d.len();
        None
    }

    /// The body of the segment that starts at `pos` (after its marker), and moves past it.
    pub fn segment(&mut self, what: &str) -> Res<&'a [u8]> {
        let d = self.data;
        if self.pos + 2 > d.len() {
            return corrupt(format!("{what} segment cut off at the end of the file"));
        }
        let len = u16::from_be_bytes([d[self.pos], d[self.pos + 1]]) as usize;
        if len < 2 || self.pos + len > d.len() {
            return corrupt(format!(
                "{what} segment of {len} bytes at byte {} runs past the end of the file",
                self.pos
            ));
        }
        let body = &d[self.pos + 2..self.pos + len];
        self.pos += len;
        Ok(body)
    }
}

/// SOF0 / SOF1 body. Precision other than 8 bits, or a component count other than 1 or 3, is
/// outside this decoder; a zero height (the size comes later in a DNL segment) too.
pub(crate) fn parse_frame(b: &[u8]) -> Res<Frame> {
    if b.len() < 6 {
        return corrupt("frame header too short");
    }
    if b[0] != 8 {
        return not_applicable(format!("{}-bit samples", b[0]));
    }
    let height = u16::from_be_bytes([b[1], b[2]]) as usize;
    let width = u16::from_be_bytes([b[3], b[4]]) as usize;
    let n = b[5] as usize;
    if width == 0 {
        return corrupt("frame header gives width 0");
    }
    if height == 0 {
        return not_applicable("height given by a DNL segment");
    }
    if n != 1 && n != 3 {
        return not_applicable(format!("{n} components"));
    }
    if b.len() < 6 + 3 * n {
        return corrupt("frame header too short for its components");
    }
    let mut comps = Vec::with_capacity(n);
    for c in b[6..6 + 3 * n].chunks_exact(3) {
        let (h, v, tq) = ((c[1] >> 4) as usize, (c[1] & 15) as usize, c[2] as usize);
        if !(1..=4).contains(&h) || !(1..=4).contains(&v) || tq > 3 {
            return corrupt(format!(
                "component {}: sampling {h}×{v} or table {tq} out of range",
                c[0]
            ));
        }
        if comps.iter().any(|o: &Component| o.id == c[0]) {
            return corrupt(format!("component id {} appears twice", c[0]));
        }
        comps.push(Component { id: c[0], h, v, tq });
    }
    Ok(Frame {
        width,
        height,
        comps,
    })
}

/// DQT body: every table it defines, as (id, 64 values in zigzag order).
pub(crate) fn parse_dqt(mut b: &[u8], out: &mut [Option<[u16; 64]>; 4]) -> Res<()> {
    while !b.is_empty() {
        let (pq, tq) = (b[0] >> 4, (b[0] & 15) as usize);
        if pq > 1 || tq > 3 {
            return corrupt(format!("quantisation table precision {pq} / id {tq}"));
        }
        let n = if pq == 0 { 64 } else { 128 };
        if b.len() < 1 + n {
            return corrupt("quantisation table cut short");
        }
        let mut t = [0u16; 64];
        for (i, v) in t.iter_mut().enumerate() {
            *v = if pq == 0 {
                b[1 + i] as u16
            } else {
                u16::from_be_bytes([b[1 + 2 * i], b[2 + 2 * i]])
            };
        }
        out[tq] = Some(t);
        b = &b[1 + n..];
    }
    Ok(())
}

/// DHT body: the tables it defines.
pub(crate) fn parse_dht(mut b: &[u8]) -> Res<Vec<HuffSpec>> {
    let mut out = Vec::new();
    while !b.is_empty() {
        if b.len() < 17 {
            return corrupt("Huffman table header cut short");
        }
        let (class, id) = (b[0] >> 4, (b[0] & 15) as usize);
        if class > 1 || id > 3 {
            return corrupt(format!("Huffman table class {class} / id {id}"));
        }
        let mut counts = [0u8; 16];
        counts.copy_from_slice(&b[1..17]);
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        if total > 256 || b.len() < 17 + total {
            return corrupt(format!("Huffman table with {total} symbols is cut short"));
        }
        out.push(HuffSpec {
            class,
            id,
            counts,
            symbols: b[17..17 + total].to_vec(),
        });
        b = &b[17 + total..];
    }
    Ok(out)
}

/// DRI body: MCUs per restart interval (0: none).
pub(crate) fn parse_dri(b: &[u8]) -> Res<usize> {
    if b.len() < 2 {
        return corrupt("restart interval segment too short");
    }
    Ok(u16::from_be_bytes([b[0], b[1]]) as usize)
}

/// SOS body against the frame. A sequential scan covers coefficients 0..=63 with no successive
/// approximation; anything else here is a broken file.
pub(crate) fn parse_sos(b: &[u8], frame: &Frame) -> Res<Vec<ScanComp>> {
    let n = *b.first().unwrap_or(&0) as usize;
    if n == 0 || n > frame.comps.len() || b.len() < 1 + 2 * n + 3 {
        return corrupt(format!("scan header with {n} components"));
    }
    let mut out: Vec<ScanComp> = Vec::with_capacity(n);
    for s in b[1..1 + 2 * n].chunks_exact(2) {
        let Some(comp) = frame.comps.iter().position(|c| c.id == s[0]) else {
            return corrupt(format!("scan names component {} the frame lacks", s[0]));
        };
        if out.iter().any(|o| o.comp == comp) {
            return corrupt(format!("scan names component {} twice", s[0]));
        }
        let (td, ta) = ((s[1] >> 4) as usize, (s[1] & 15) as usize);
        if td > 3 || ta > 3 {
            return corrupt(format!("scan selects Huffman tables {td} / {ta}"));
        }
        out.push(ScanComp { comp, td, ta });
    }
    let p = &b[1 + 2 * n..];
    if p[0] != 0 || p[1] != 63 || p[2] != 0 {
        return corrupt(format!(
            "sequential scan with spectral range {}..={} and approximation {:#04x}",
            p[0], p[1], p[2]
        ));
    }
    Ok(out)
}

/// APP14 body: the Adobe colour transform flag, if the segment is Adobe's.
pub(crate) fn parse_adobe(b: &[u8]) -> Option<u8> {
    (b.len() >= 12 && &b[..5] == b"Adobe").then(|| b[11])
}
