//! A sequential (baseline / extended, Huffman, 8-bit) JPEG decoder that outputs RGB at 1/2, 1/4
//! or 1/8 of the frame's size, each output pixel the area mean of the `k × k` pixels it covers.
//!
//! The scaling happens in the DCT domain (`scaled_idct`): every component lands directly at the
//! output resolution (a chroma plane subsampled by `s` is decoded at scale `k / s`), so there is
//! no full-size IDCT, no chroma upsampling and no full-size buffer; what is left is the entropy
//! decoding (`huffman`, `scan`), which reads every bit of the file whatever the scale.
//!
//! Files it does not handle (progressive, arithmetic-coded, 12-bit, lossless, CMYK or RGB
//! colour, sampling ratios other than 1 or 2) give [`Scaled::NotApplicable`] before any pixel is
//! decoded, so the caller can use a full decoder; a broken file is a [`DataError`].

mod color;
mod huffman;
mod markers;
mod scaled_idct;
mod scan;

use std::path::Path;

use image::RgbImage;

use crate::data::error::DataError;
use crate::data::limits::{MAX_FRAME_BYTES, MAX_FRAME_SIDE};
use huffman::HuffTable;
use markers::{corrupt, not_applicable, Fail, Frame, Reader, Res};
use scaled_idct::Plane;
use scan::{ScanGeom, ScanPart};

/// The outcome of [`decode_scaled`] on a readable file.
#[derive(Debug)]
pub enum Scaled {
    /// The frame (`frame`: its full width and height) at `1/k` of its size,
    /// `ceil(w / k) × ceil(h / k)`.
    Image {
        img: RgbImage,
        k: usize,
        frame: (usize, usize),
    },
    /// This decoder does not handle the file (the reason); nothing is wrong with it as far as
    /// was read.
    NotApplicable(String),
}

/// Decodes `bytes` (a JPEG; `path` names it in errors) at the scale `choose(width, height)`
/// picks: 2, 4 or 8, or `None` for none (the result is then `NotApplicable`).
pub fn decode_scaled(
    bytes: &[u8],
    path: &Path,
    choose: impl FnOnce(usize, usize) -> Option<usize>,
) -> Result<Scaled, DataError> {
    match decode(bytes, choose) {
        Ok((img, k, frame)) => Ok(Scaled::Image { img, k, frame }),
        Err(Fail::NotApplicable(why)) => Ok(Scaled::NotApplicable(why)),
        Err(Fail::Corrupt(why)) => Err(DataError::new(path, format!("corrupt JPEG: {why}"))),
    }
}

/// The frame, its scale and its component planes at the output resolution.
struct Layout {
    frame: Frame,
    k: usize,
    /// Largest sampling factors (1 × 1 for a grey frame, whose one component is never
    /// interleaved).
    hmax: usize,
    vmax: usize,
    mcus_x: usize,
    mcus_y: usize,
    planes: Vec<Plane>,
    coded: Vec<bool>,
}

#[derive(Default)]
struct State {
    qt: [Option<[u16; 64]>; 4],
    dc: [Option<HuffTable>; 4],
    ac: [Option<HuffTable>; 4],
    restart: usize,
    adobe: Option<u8>,
    layout: Option<Layout>,
}

fn decode(
    bytes: &[u8],
    choose: impl FnOnce(usize, usize) -> Option<usize>,
) -> Res<(RgbImage, usize, (usize, usize))> {
    let mut r = Reader::new(bytes);
    r.expect_soi()?;
    let mut st = State::default();
    let mut choose = Some(choose);
    while let Some(m) = r.next_marker() {
        match m {
            0xC0 | 0xC1 => {
                let f = markers::parse_frame(r.segment("frame header")?)?;
                let Some(choose) = choose.take() else {
                    return corrupt("a second frame header");
                };
                st.layout = Some(layout(f, choose)?);
            }
            0xC2 | 0xC6 | 0xCA | 0xCE => return not_applicable("progressive JPEG"),
            0xC3 | 0xC7 | 0xCB | 0xCF => return not_applicable("lossless JPEG"),
            0xC5 | 0xC9 | 0xCD | 0xCC => return not_applicable("arithmetic-coded JPEG"),
            0xC4 => {
                for spec in markers::parse_dht(r.segment("Huffman table")?)? {
                    let t = HuffTable::build(&spec, spec.class == 0)?;
                    let slot = if spec.class == 0 {
                        &mut st.dc
                    } else {
                        &mut st.ac
                    };
                    slot[spec.id] = Some(t);
                }
            }
            0xDB => markers::parse_dqt(r.segment("quantisation table")?, &mut st.qt)?,
            0xDD => st.restart = markers::parse_dri(r.segment("restart interval")?)?,
            0xDA => {
                let body = r.segment("scan header")?;
                r.pos = scan(&mut st, body, bytes, r.pos)?;
            }
            0xD9 => break,
            0xD8 => return corrupt("a second start-of-image marker"),
            0xDC => return not_applicable("height given by a DNL segment"),
            // Markers without a length: a stray restart, TEM.
            0xD0..=0xD7 | 0x01 => {}
            0xEE => {
                if let Some(t) = markers::parse_adobe(r.segment("APP14")?) {
                    st.adobe = Some(t);
                }
            }
            _ => {
                r.segment("marker")?;
            }
        }
    }
    let Some(lay) = st.layout else {
        return corrupt("no frame header");
    };
    if let Some(c) = lay.coded.iter().position(|&c| !c) {
        return corrupt(format!(
            "component {} has no scan (the file ends at byte {})",
            lay.frame.comps[c].id,
            bytes.len()
        ));
    }
    colour_ok(&lay.frame, st.adobe)?;
    let frame = (lay.frame.width, lay.frame.height);
    Ok((to_rgb(&lay), lay.k, frame))
}

/// Only YCbCr is converted here: an Adobe transform other than YCbCr, or components named R, G,
/// B (which libjpeg and zune-jpeg read as RGB), go to the full decoder.
fn colour_ok(f: &Frame, adobe: Option<u8>) -> Res<()> {
    if f.comps.len() == 3 {
        if let Some(t) = adobe.filter(|&t| t != 1) {
            return not_applicable(format!("Adobe colour transform {t}"));
        }
        if f.comps.iter().map(|c| c.id).eq(*b"RGB") {
            return not_applicable("RGB components");
        }
    }
    Ok(())
}

/// Checks the frame against the limits and the supported sampling, and allocates the planes.
fn layout(frame: Frame, choose: impl FnOnce(usize, usize) -> Option<usize>) -> Res<Layout> {
    let (w, h) = (frame.width, frame.height);
    if w > MAX_FRAME_SIDE as usize
        || h > MAX_FRAME_SIDE as usize
        || (w * h) as u64 * 4 > MAX_FRAME_BYTES
    {
        return corrupt(format!(
            "the header claims {w}×{h} pixels; frames may be at most {MAX_FRAME_SIDE} pixels a \
             side and {} MiB decoded",
            MAX_FRAME_BYTES >> 20
        ));
    }
    let k = match choose(w, h) {
        Some(k @ (2 | 4 | 8)) => k,
        Some(k) => return not_applicable(format!("scale 1/{k}")),
        None => return not_applicable("no scale fits"),
    };
    let single = frame.comps.len() == 1;
    let factors = |c: &markers::Component| if single { (1, 1) } else { (c.h, c.v) };
    let hmax = frame.comps.iter().map(|c| factors(c).0).max().unwrap_or(1);
    let vmax = frame.comps.iter().map(|c| factors(c).1).max().unwrap_or(1);
    let (mcus_x, mcus_y) = (w.div_ceil(8 * hmax), h.div_ceil(8 * vmax));
    let mut planes = Vec::with_capacity(frame.comps.len());
    for c in &frame.comps {
        let (ch, cv) = factors(c);
        let (sx, sy) = (hmax / ch, vmax / cv);
        if hmax % ch != 0 || vmax % cv != 0 || sx > 2 || sy > 2 {
            return not_applicable(format!(
                "sampling factors {}",
                frame
                    .comps
                    .iter()
                    .map(|c| format!("{}×{}", c.h, c.v))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        // A sample of this component spans s full-size pixels, so a block spans 8·s / k outputs.
        let (nx, ny) = (8 * sx / k, 8 * sy / k);
        let stride = mcus_x * ch * nx;
        planes.push(Plane {
            data: vec![0; stride * mcus_y * cv * ny],
            stride,
            nx,
            ny,
        });
    }
    let coded = vec![false; frame.comps.len()];
    Ok(Layout {
        frame,
        k,
        hmax,
        vmax,
        mcus_x,
        mcus_y,
        planes,
        coded,
    })
}

/// Decodes one scan whose entropy data start at `pos`; returns where they end.
fn scan(st: &mut State, body: &[u8], data: &[u8], pos: usize) -> Res<usize> {
    let Some(lay) = st.layout.as_mut() else {
        return corrupt("a scan before the frame header");
    };
    let sc = markers::parse_sos(body, &lay.frame)?;
    colour_ok(&lay.frame, st.adobe)?;
    let single = lay.frame.comps.len() == 1;
    let mut tables = Vec::with_capacity(sc.len());
    for s in &sc {
        let c = &lay.frame.comps[s.comp];
        let Some(q) = &st.qt[c.tq] else {
            return corrupt(format!("quantisation table {} is not defined", c.tq));
        };
        let p = &lay.planes[s.comp];
        tables.push(scaled_idct::block_table(q, p.nx, p.ny));
    }
    let mut parts = Vec::with_capacity(sc.len());
    for (s, table) in sc.iter().zip(&tables) {
        let (Some(dc), Some(ac)) = (&st.dc[s.td], &st.ac[s.ta]) else {
            return corrupt(format!("Huffman table {} / {} is not defined", s.td, s.ta));
        };
        let c = &lay.frame.comps[s.comp];
        let (h, v) = if sc.len() == 1 || single {
            (1, 1)
        } else {
            (c.h, c.v)
        };
        parts.push(ScanPart {
            dc,
            ac,
            table,
            h,
            v,
            plane: s.comp,
        });
    }
    let (mcus_x, mcus_y) = if sc.len() == 1 {
        // One component: its own blocks in raster order, one per MCU, over its own extent.
        let c = &lay.frame.comps[sc[0].comp];
        let (ch, cv) = if single { (1, 1) } else { (c.h, c.v) };
        let cw = (lay.frame.width * ch).div_ceil(lay.hmax);
        let chh = (lay.frame.height * cv).div_ceil(lay.vmax);
        (cw.div_ceil(8), chh.div_ceil(8))
    } else {
        (lay.mcus_x, lay.mcus_y)
    };
    let geom = ScanGeom {
        mcus_x,
        mcus_y,
        restart: st.restart,
    };
    let mut br = huffman::BitReader::new(data, pos);
    scan::run_scan(&mut br, &parts, &geom, &mut lay.planes)?;
    for s in &sc {
        lay.coded[s.comp] = true;
    }
    Ok(br.pos)
}

/// The planes, cropped to `ceil(w / k) × ceil(h / k)`, as RGB.
fn to_rgb(lay: &Layout) -> RgbImage {
    let (w, h) = (
        lay.frame.width.div_ceil(lay.k),
        lay.frame.height.div_ceil(lay.k),
    );
    let mut out = vec![0u8; w * h * 3];
    let p = &lay.planes;
    for (y, row) in out.chunks_exact_mut(w * 3).enumerate() {
        let at = |i: usize| &p[i].data[y * p[i].stride..y * p[i].stride + w];
        if p.len() == 1 {
            color::grey_to_rgb_row(at(0), row);
        } else {
            color::ycc_to_rgb_row(at(0), at(1), at(2), row);
        }
    }
    RgbImage::from_raw(w as u32, h as u32, out).expect("buffer size matches")
}
