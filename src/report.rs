//! `lieposenet report`: the paper's figures as PNG files, drawn from the trainers' metrics.json.
//!
//! * Fig. 4 (`fig4_rotation_vs_epoch.png`): median rotation error (°) against epoch, one coloured
//!   polyline with markers per run and a legend of run names.
//! * Fig. 3 (`fig3_errors_at_epoch.png`): bars of each run's median rotation error (left panel)
//!   and median translation error (right panel, same width) at one epoch.
//!
//! There is no font or plotting crate: a tiny RGB `Canvas` and a built-in 5×7 bitmap font do
//! the drawing. Colours are exact (no anti-aliasing), so run `i` is drawn in `PALETTE[i % 10]`.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use image::{ImageEncoder, RgbImage};

/// Colour of run `i` is `PALETTE[i % PALETTE.len()]` (matplotlib's "tab10").
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// Height of both figures in pixels; their widths grow with the run names and the run count.
pub const FIG_HEIGHT: u32 = 560;

pub const FIG4_FILE: &str = "fig4_rotation_vs_epoch.png";
pub const FIG3_FILE: &str = "fig3_errors_at_epoch.png";

const WHITE: [u8; 3] = [255, 255, 255];
const BLACK: [u8; 3] = [0, 0, 0];
const GRID: [u8; 3] = [225, 225, 225];
/// Text scale: 5×7 glyphs drawn 2× are readable at a glance.
const S: i32 = 2;
/// Names longer than this are cut with ".." so one long folder name cannot blow up the figure.
const MAX_NAME: usize = 32;

/// One epoch's medians; `None` where the trainer wrote `null` (e.g. a diverged, NaN epoch).
#[derive(Debug, Clone, PartialEq)]
pub struct EpochPoint {
    pub epoch: usize,
    pub median_t_m: Option<f64>,
    pub median_r_deg: Option<f64>,
}

/// A run's name (its folder's name) and its epochs sorted by epoch number. For a group of
/// seeds ([`crate::seeds`]) the epochs hold the means and `band` the rotation error's
/// `(epoch, mean − std, mean + std)`.
#[derive(Debug, Clone, PartialEq)]
pub struct RunMetrics {
    pub name: String,
    pub epochs: Vec<EpochPoint>,
    pub band: Vec<(usize, f64, f64)>,
}

/// Colour of the constant predictor's line in Fig. 4.
pub const CONSTANT_COLOUR: [u8; 3] = [90, 90, 90];

/// The lines to draw and the constant predictor's `(median m, median °)`, if recorded.
type Merged = (Vec<RunMetrics>, Option<(f64, f64)>);

/// Runs of one configuration (differing only in seed) become one line: the mean per epoch,
/// with a ±1 std band for rotation. Single runs stay as they are.
fn merge_seeds(runs: &[PathBuf], single: Vec<RunMetrics>) -> Result<Merged> {
    let groups = crate::seeds::load_groups(runs)?;
    let constant = groups
        .iter()
        .find_map(|g| g.baseline())
        .map(|b| (b.median_t_m, b.median_r_deg));
    if groups.len() == single.len() {
        return Ok((single, constant));
    }
    let merged = groups
        .iter()
        .map(|g| {
            let mut band = Vec::new();
            let epochs = g
                .epochs()
                .into_iter()
                .map(|e| {
                    let (t, r) = g.at(e);
                    if let Some(r) = r {
                        band.push((e, r.mean - r.std, r.mean + r.std));
                    }
                    EpochPoint {
                        epoch: e,
                        median_t_m: t.map(|t| t.mean),
                        median_r_deg: r.map(|r| r.mean),
                    }
                })
                .collect();
            let name = if g.runs.len() > 1 {
                format!("{} ({} seeds)", g.name, g.runs.len())
            } else {
                g.name.clone()
            };
            RunMetrics { name, epochs, band }
        })
        .collect();
    Ok((merged, constant))
}

/// Reads RUN/metrics.json for each run, writes OUT/fig4_rotation_vs_epoch.png and
/// OUT/fig3_errors_at_epoch.png; returns the paths written.
pub fn report(runs: &[PathBuf], out: &Path, bar_epoch: usize) -> Result<Vec<PathBuf>> {
    if runs.is_empty() {
        bail!("report: no run folders given");
    }
    if bar_epoch == 0 {
        bail!("report: the bar-chart epoch must be at least 1 (epochs count from 1)");
    }
    let metrics = runs
        .iter()
        .map(|r| load_run(r))
        .collect::<Result<Vec<_>>>()?;
    let (metrics, constant) = merge_seeds(runs, metrics)?;
    fs::create_dir_all(out).with_context(|| format!("creating output folder {}", out.display()))?;

    let fig4 = out.join(FIG4_FILE);
    write_png_atomic(
        &fig4_rotation_vs_epoch(&metrics, constant.map(|c| c.1)).img,
        &fig4,
    )?;
    // The constant predictor is one more bar, at every epoch the same.
    let mut bars = metrics.clone();
    if let Some((t, r)) = constant {
        bars.push(RunMetrics {
            name: "constant".into(),
            epochs: vec![EpochPoint {
                epoch: bar_epoch,
                median_t_m: Some(t),
                median_r_deg: Some(r),
            }],
            band: vec![],
        });
    }
    let fig3 = out.join(FIG3_FILE);
    write_png_atomic(&fig3_errors_at_epoch(&bars, bar_epoch).img, &fig3)?;
    let mut files = vec![fig4, fig3];
    // lie-full runs evaluated with `eval --uncertainty`: reliability and sparsification (SVG).
    files.extend(crate::uncertainty::figures(runs, out)?);
    Ok(files)
}

/// Reads and checks RUN/metrics.json.
pub fn load_run(run: &Path) -> Result<RunMetrics> {
    let file = run.join("metrics.json");
    let text = fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
    let mut epochs = parse_metrics(&text).with_context(|| format!("in {}", file.display()))?;
    if epochs.is_empty() {
        bail!(
            "{}: the run has no epochs (\"epochs\" is empty), nothing to plot",
            file.display()
        );
    }
    epochs.sort_by_key(|e| e.epoch);
    if let Some(w) = epochs.windows(2).find(|w| w[0].epoch == w[1].epoch) {
        bail!("{}: epoch {} appears twice", file.display(), w[0].epoch);
    }
    Ok(RunMetrics {
        name: run_name(run),
        epochs,
        band: vec![],
    })
}

fn run_name(run: &Path) -> String {
    // `runs/logq/` and `runs/logq` both give `logq`; `.` falls back to the absolute folder.
    let name = run
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .or_else(|| {
            run.canonicalize()
                .ok()
                .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        })
        .unwrap_or_else(|| run.display().to_string());
    if name.chars().count() > MAX_NAME {
        let cut: String = name.chars().take(MAX_NAME - 2).collect();
        format!("{cut}..")
    } else {
        name
    }
}

fn parse_metrics(text: &str) -> Result<Vec<EpochPoint>> {
    let v: serde_json::Value = serde_json::from_str(text).context("invalid JSON")?;
    let epochs = v
        .get("epochs")
        .ok_or_else(|| anyhow!("no \"epochs\" field"))?
        .as_array()
        .ok_or_else(|| anyhow!("\"epochs\" is not an array"))?;
    epochs
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let epoch = e
                .get("epoch")
                .and_then(|x| x.as_u64())
                .ok_or_else(|| anyhow!("epochs[{i}]: \"epoch\" missing or not a whole number"))?;
            Ok(EpochPoint {
                epoch: epoch as usize,
                median_t_m: optional_number(e, "median_t_m", i)?,
                median_r_deg: optional_number(e, "median_r_deg", i)?,
            })
        })
        .collect()
}

/// A field that must be present and be a number or `null` (serde_json writes NaN as `null`).
fn optional_number(e: &serde_json::Value, key: &str, i: usize) -> Result<Option<f64>> {
    match e.get(key) {
        None => bail!("epochs[{i}]: no \"{key}\" field"),
        Some(serde_json::Value::Null) => Ok(None),
        Some(x) => x
            .as_f64()
            .filter(|x| x.is_finite())
            .map(Some)
            .ok_or_else(|| anyhow!("epochs[{i}]: \"{key}\" is not a number: {x}")),
    }
}

fn write_png_atomic(img: &RgbImage, path: &Path) -> Result<()> {
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .with_context(|| format!("encoding {}", path.display()))?;
    // The temp file sits next to the target so the rename stays on one file system.
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
    let write = || -> std::io::Result<()> {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(&bytes)?;
        f.sync_all()?;
        fs::rename(&tmp, path)
    };
    write().map_err(|e| {
        let _ = fs::remove_file(&tmp);
        anyhow!("writing {}: {e}", path.display())
    })
}

// ---------------------------------------------------------------------------------------------
// Figures
// ---------------------------------------------------------------------------------------------

fn run_color(i: usize) -> [u8; 3] {
    PALETTE[i % PALETTE.len()]
}

/// Marker shape of run `i`: shapes cycle too, so colour-blind readers and runs past the
/// tenth still tell the lines apart.
fn run_marker(i: usize) -> Marker {
    [
        Marker::Circle,
        Marker::Square,
        Marker::Triangle,
        Marker::Diamond,
    ][i % 4]
}

/// Plot area in canvas pixels, with data ranges mapped linearly onto it.
struct Axes {
    left: i32,
    top: i32,
    w: i32,
    h: i32,
    x: (f64, f64),
    y: (f64, f64),
}

impl Axes {
    fn px(&self, x: f64) -> i32 {
        self.left + ((x - self.x.0) / (self.x.1 - self.x.0) * self.w as f64).round() as i32
    }
    fn py(&self, y: f64) -> i32 {
        self.top + self.h - ((y - self.y.0) / (self.y.1 - self.y.0) * self.h as f64).round() as i32
    }
    fn bottom(&self) -> i32 {
        self.top + self.h
    }

    /// Horizontal grid lines, y ticks with labels, the frame and the y-axis title.
    fn draw_y(&self, c: &mut Canvas, step: f64, title: &str) {
        let decimals = decimals_for(step);
        let n = ((self.y.1 - self.y.0) / step).round() as i32;
        for k in 0..=n {
            let v = self.y.0 + k as f64 * step;
            let y = self.py(v);
            c.fill_rect(self.left, y, self.w, 1, GRID);
            c.fill_rect(self.left - 6, y, 6, 2, BLACK);
            let label = format!("{v:.decimals$}");
            c.text_right(self.left - 10, y - 3 * S, &label, BLACK);
        }
        let widest = (0..=n)
            .map(|k| text_width(&format!("{:.decimals$}", self.y.0 + k as f64 * step)))
            .max()
            .unwrap_or(0);
        let x = self.left - 10 - widest - 10 - 8 * S;
        c.text_vertical(x, self.top + self.h / 2, title, BLACK);
    }

    fn draw_frame(&self, c: &mut Canvas) {
        c.fill_rect(self.left - 1, self.top, 2, self.h + 1, BLACK);
        c.fill_rect(self.left - 1, self.bottom(), self.w + 2, 2, BLACK);
    }
}

/// Fig. 4: median rotation error against epoch, one polyline per run (a ±1 std band behind a
/// group of seeds), and the constant predictor's error as a dashed grey line.
fn fig4_rotation_vs_epoch(runs: &[RunMetrics], constant_r: Option<f64>) -> Canvas {
    let mut names: Vec<String> = runs.iter().map(|r| r.name.clone()).collect();
    if constant_r.is_some() {
        names.push("constant predictor".into());
    }
    let legend_w = names.iter().map(|n| text_width(n)).max().unwrap_or(0) + 70;
    let (plot_left, plot_w) = (110, 640);
    let width = plot_left + plot_w + 30 + legend_w + 20;
    let mut c = Canvas::new(width as u32, FIG_HEIGHT);

    let lo = runs.iter().map(|r| r.epochs[0].epoch).min().unwrap_or(1);
    let hi = runs
        .iter()
        .map(|r| r.epochs.last().map_or(1, |e| e.epoch))
        .max()
        .unwrap_or(1);
    let (x_lo, x_hi) = if lo == hi {
        (lo.saturating_sub(1) as f64, (hi + 1) as f64)
    } else {
        (lo as f64, hi as f64)
    };
    let y_max = runs
        .iter()
        .flat_map(|r| {
            r.epochs
                .iter()
                .filter_map(|e| e.median_r_deg)
                .chain(r.band.iter().map(|b| b.2))
        })
        .chain(constant_r)
        .fold(0.0, f64::max);
    let (y_step, y_top) = nice_axis(y_max, 6);
    let ax = Axes {
        left: plot_left,
        top: 70,
        w: plot_w,
        h: FIG_HEIGHT as i32 - 70 - 90,
        x: (x_lo, x_hi),
        y: (0.0, y_top),
    };

    c.text_centered(
        ax.left + ax.w / 2,
        20,
        "Median rotation error (°) against epoch",
        BLACK,
    );
    ax.draw_y(&mut c, y_step, "Median rotation error (°)");
    // Whole-number epoch ticks at a round step.
    let x_step = nice_axis(x_hi - x_lo, 10).0.max(1.0).round() as usize;
    let first = (x_lo as usize).div_ceil(x_step) * x_step;
    for e in (first..=x_hi as usize).step_by(x_step) {
        let x = ax.px(e as f64);
        c.fill_rect(x, ax.bottom(), 2, 6, BLACK);
        c.text_centered(x, ax.bottom() + 12, &e.to_string(), BLACK);
    }
    c.text_centered(ax.left + ax.w / 2, ax.bottom() + 44, "Epoch", BLACK);
    ax.draw_frame(&mut c);

    // Bands first, so every line stays on top; a light tint of the run's colour.
    for (i, run) in runs.iter().enumerate() {
        let col = run_color(i);
        let tint = col.map(|v| (v as u32 * 3 / 10 + 255 * 7 / 10) as u8);
        for w in run.band.windows(2) {
            let (x0, x1) = (ax.px(w[0].0 as f64), ax.px(w[1].0 as f64));
            for x in x0..=x1 {
                let f = if x1 > x0 {
                    (x - x0) as f64 / (x1 - x0) as f64
                } else {
                    0.0
                };
                let lo = (w[0].1 + f * (w[1].1 - w[0].1)).max(0.0);
                let hi = w[0].2 + f * (w[1].2 - w[0].2);
                let (ylo, yhi) = (ax.py(lo), ax.py(hi));
                c.fill_rect(x, yhi, 1, ylo - yhi + 1, tint);
            }
        }
    }
    if let Some(r) = constant_r {
        let y = ax.py(r);
        let mut x = ax.left;
        while x < ax.left + ax.w {
            c.fill_rect(x, y - 1, 12.min(ax.left + ax.w - x), 3, CONSTANT_COLOUR);
            x += 20;
        }
    }
    for (i, run) in runs.iter().enumerate() {
        let (col, marker) = (run_color(i), run_marker(i));
        // A missing (null) value breaks the line instead of bridging the gap.
        let mut prev: Option<(i32, i32)> = None;
        for e in &run.epochs {
            let p = e.median_r_deg.map(|r| (ax.px(e.epoch as f64), ax.py(r)));
            if let (Some(a), Some(b)) = (prev, p) {
                c.line(a.0, a.1, b.0, b.1, 3, col);
            }
            prev = p;
        }
        for e in &run.epochs {
            if let Some(r) = e.median_r_deg {
                c.marker(ax.px(e.epoch as f64), ax.py(r), 5, marker, col);
            }
        }
    }

    // Legend to the right of the plot, so it never hides a line.
    let (lx, ly) = (ax.left + ax.w + 30, ax.top);
    let rows = names.len() as i32;
    c.fill_rect(lx, ly, legend_w, rows * 26 + 12, [250, 250, 250]);
    c.rect_outline(lx, ly, legend_w, rows * 26 + 12, [170, 170, 170]);
    for (i, name) in names.iter().enumerate() {
        let y = ly + 19 + i as i32 * 26;
        if i == runs.len() {
            c.fill_rect(lx + 10, y - 1, 12, 3, CONSTANT_COLOUR);
            c.fill_rect(lx + 30, y - 1, 12, 3, CONSTANT_COLOUR);
            c.text(lx + 56, y - 3 * S, name, BLACK);
            continue;
        }
        c.line(lx + 10, y, lx + 46, y, 3, run_color(i));
        c.marker(lx + 28, y, 5, run_marker(i), run_color(i));
        c.text(lx + 56, y - 3 * S, name, BLACK);
    }
    c
}

/// The epoch whose value a bar shows: `want` itself, else the last logged epoch before it
/// (a shorter run), else the run's first epoch (a run that logged only later epochs).
fn bar_point(run: &RunMetrics, want: usize) -> &EpochPoint {
    run.epochs
        .iter()
        .rev()
        .find(|e| e.epoch <= want)
        .unwrap_or(&run.epochs[0])
}

/// Fig. 3: bars of each run's median rotation (left panel) and translation (right panel)
/// error at `want`; a run without that epoch uses the nearest and its label says which.
fn fig3_errors_at_epoch(runs: &[RunMetrics], want: usize) -> Canvas {
    let points: Vec<&EpochPoint> = runs.iter().map(|r| bar_point(r, want)).collect();
    let labels: Vec<(String, Option<String>)> = runs
        .iter()
        .zip(&points)
        .map(|(r, p)| {
            let note = (p.epoch != want).then(|| format!("(epoch {})", p.epoch));
            (r.name.clone(), note)
        })
        .collect();
    let label_w = labels
        .iter()
        .map(|(n, note)| text_width(n).max(note.as_deref().map_or(0, text_width)))
        .max()
        .unwrap_or(0);
    let slot = (label_w + 16).max(80);
    let n = runs.len() as i32;
    let (margin_l, margin_r) = (110, 30);
    let panel_w = margin_l + n * slot + margin_r;
    let title = format!("Median errors at epoch {want}");
    let width = (2 * panel_w).max(text_width(&title) + 40);
    let mut c = Canvas::new(width as u32, FIG_HEIGHT);
    c.text_centered(width / 2, 16, &title, BLACK);

    type Get = fn(&EpochPoint) -> Option<f64>;
    let panels: [(&str, &str, Get, usize); 2] = [
        (
            "Rotation",
            "Median rotation error (°)",
            |p| p.median_r_deg,
            1,
        ),
        (
            "Translation",
            "Median translation error (m)",
            |p| p.median_t_m,
            2,
        ),
    ];
    for (k, (name, y_title, get, decimals)) in panels.into_iter().enumerate() {
        // Panels are centred, so the rotation panel is the left half and translation the right.
        let left = (width - 2 * panel_w) / 2 + k as i32 * panel_w + margin_l;
        let values: Vec<Option<f64>> = points.iter().map(|p| get(p)).collect();
        // Headroom above the tallest bar for its value label.
        let y_max = values.iter().flatten().fold(0.0, |m: f64, v| m.max(*v)) * 1.12;
        let (step, top) = nice_axis(y_max, 6);
        let ax = Axes {
            left,
            top: 80,
            w: n * slot,
            h: FIG_HEIGHT as i32 - 80 - 80,
            x: (0.0, n as f64),
            y: (0.0, top),
        };
        c.text_centered(ax.left + ax.w / 2, 50, name, BLACK);
        ax.draw_y(&mut c, step, y_title);
        for (i, v) in values.iter().enumerate() {
            let cx = ax.px(i as f64 + 0.5);
            let bar_w = (slot * 3 / 5).min(60);
            match v {
                Some(v) => {
                    let y = ax.py(*v);
                    c.fill_rect(cx - bar_w / 2, y, bar_w, ax.bottom() - y, run_color(i));
                    c.text_centered(cx, y - 8 * S, &format!("{v:.decimals$}"), BLACK);
                }
                None => c.text_centered(cx, ax.bottom() - 10 * S, "n/a", BLACK),
            }
            let (label, note) = &labels[i];
            c.text_centered(cx, ax.bottom() + 12, label, BLACK);
            if let Some(note) = note {
                c.text_centered(cx, ax.bottom() + 12 + 10 * S, note, BLACK);
            }
        }
        ax.draw_frame(&mut c);
    }
    c
}

/// A round tick step (1, 2 or 5 × 10^k) giving about `target` ticks over [0, max], and the
/// axis top (a multiple of the step at or above `max`).
fn nice_axis(max: f64, target: usize) -> (f64, f64) {
    let max = if max.is_finite() && max > 0.0 {
        max
    } else {
        1.0
    };
    let raw = max / target as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = match raw / mag {
        r if r <= 1.0 => mag,
        r if r <= 2.0 => 2.0 * mag,
        r if r <= 5.0 => 5.0 * mag,
        _ => 10.0 * mag,
    };
    // The small slack stops 0.30000000004 / 0.1 from adding a whole empty step.
    (step, (max / step - 1e-9).ceil().max(1.0) * step)
}

/// Decimals that print every multiple of `step` exactly (steps are 1, 2 or 5 × 10^k).
fn decimals_for(step: f64) -> usize {
    (-step.log10().floor()).max(0.0) as usize
}

// ---------------------------------------------------------------------------------------------
// Canvas
// ---------------------------------------------------------------------------------------------

#[derive(Clone, Copy)]
enum Marker {
    Circle,
    Square,
    Triangle,
    Diamond,
}

/// An RGB image with clipped drawing primitives; coordinates are signed so shapes may run
/// off the edge.
struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn new(w: u32, h: u32) -> Self {
        Canvas {
            img: RgbImage::from_pixel(w, h, image::Rgb(WHITE)),
        }
    }

    fn put(&mut self, x: i32, y: i32, col: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, image::Rgb(col));
        }
    }

    fn fill_rect(&mut self, x: i32, y: i32, w: i32, h: i32, col: [u8; 3]) {
        for yy in y..y + h {
            for xx in x..x + w {
                self.put(xx, yy, col);
            }
        }
    }

    fn rect_outline(&mut self, x: i32, y: i32, w: i32, h: i32, col: [u8; 3]) {
        self.fill_rect(x, y, w, 1, col);
        self.fill_rect(x, y + h - 1, w, 1, col);
        self.fill_rect(x, y, 1, h, col);
        self.fill_rect(x + w - 1, y, 1, h, col);
    }

    /// A segment `thick` pixels wide with round ends: every pixel whose centre lies within
    /// thick/2 of the segment, so consecutive segments join without gaps.
    fn line(&mut self, x0: i32, y0: i32, x1: i32, y1: i32, thick: i32, col: [u8; 3]) {
        let r = thick as f64 / 2.0;
        let (ax, ay, bx, by) = (x0 as f64, y0 as f64, x1 as f64, y1 as f64);
        let (dx, dy) = (bx - ax, by - ay);
        let len2 = dx * dx + dy * dy;
        let pad = thick / 2 + 1;
        for y in y0.min(y1) - pad..=y0.max(y1) + pad {
            for x in x0.min(x1) - pad..=x0.max(x1) + pad {
                let (px, py) = (x as f64, y as f64);
                let t = if len2 > 0.0 {
                    (((px - ax) * dx + (py - ay) * dy) / len2).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                let (ex, ey) = (ax + t * dx - px, ay + t * dy - py);
                if ex * ex + ey * ey <= r * r {
                    self.put(x, y, col);
                }
            }
        }
    }

    fn marker(&mut self, cx: i32, cy: i32, r: i32, shape: Marker, col: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                let inside = match shape {
                    Marker::Circle => dx * dx + dy * dy <= r * r + r / 2,
                    Marker::Square => dx.abs() < r && dy.abs() < r,
                    Marker::Diamond => dx.abs() + dy.abs() <= r,
                    // Upward triangle: half-width grows from 0 at the top to r at the bottom.
                    Marker::Triangle => 2 * dx.abs() <= dy + r,
                };
                if inside {
                    self.put(cx + dx, cy + dy, col);
                }
            }
        }
    }

    /// Text with its top-left corner at (x, y).
    fn text(&mut self, x: i32, y: i32, s: &str, col: [u8; 3]) {
        self.glyphs(s, col, |gx, gy| (x + gx, y + gy));
    }

    fn text_centered(&mut self, cx: i32, y: i32, s: &str, col: [u8; 3]) {
        self.text(cx - text_width(s) / 2, y, s, col);
    }

    fn text_right(&mut self, right: i32, y: i32, s: &str, col: [u8; 3]) {
        self.text(right - text_width(s), y, s, col);
    }

    /// Text turned 90° anticlockwise (read bottom to top), centred on `cy`, its glyph tops
    /// at column `x`.
    fn text_vertical(&mut self, x: i32, cy: i32, s: &str, col: [u8; 3]) {
        let base = cy + text_width(s) / 2;
        self.glyphs(s, col, |gx, gy| (x + gy, base - gx - S + 1));
    }

    /// Draws each lit font pixel as an S×S block at `to(x, y)` (unrotated text offsets of the
    /// block's top-left corner).
    fn glyphs(&mut self, s: &str, col: [u8; 3], to: impl Fn(i32, i32) -> (i32, i32)) {
        for (k, ch) in s.chars().enumerate() {
            let rows = glyph(ch);
            for (r, bits) in rows.iter().enumerate() {
                for c in 0..5 {
                    if bits & (0b10000 >> c) != 0 {
                        let (gx, gy) = ((k as i32 * 6 + c) * S, r as i32 * S);
                        for by in 0..S {
                            for bx in 0..S {
                                let (px, py) = to(gx + bx, gy + by);
                                self.put(px, py, col);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Width in pixels of `s` drawn at scale S: 5 columns plus 1 of spacing per glyph.
fn text_width(s: &str) -> i32 {
    let n = s.chars().count() as i32;
    if n == 0 {
        0
    } else {
        (n * 6 - 1) * S
    }
}

/// 5×7 glyphs plus an 8th row for the descenders of g j p q y; one byte per row, bit 4 the
/// leftmost column. Unknown characters draw as '?'.
fn glyph(c: char) -> [u8; 8] {
    match c {
        ' ' => [0; 8],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E, 0x00],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E, 0x00],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F, 0x00],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E, 0x00],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02, 0x00],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E, 0x00],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E, 0x00],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08, 0x00],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E, 0x00],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C, 0x00],
        'A' => [0x0E, 0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x00],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E, 0x00],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E, 0x00],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C, 0x00],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F, 0x00],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10, 0x00],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F, 0x00],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11, 0x00],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E, 0x00],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C, 0x00],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11, 0x00],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F, 0x00],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11, 0x00],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11, 0x00],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E, 0x00],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10, 0x00],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D, 0x00],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11, 0x00],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E, 0x00],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04, 0x00],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E, 0x00],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04, 0x00],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A, 0x00],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11, 0x00],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04, 0x00],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F, 0x00],
        'a' => [0x00, 0x00, 0x0E, 0x01, 0x0F, 0x11, 0x0F, 0x00],
        'b' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1E, 0x00],
        'c' => [0x00, 0x00, 0x0E, 0x10, 0x10, 0x11, 0x0E, 0x00],
        'd' => [0x01, 0x01, 0x0D, 0x13, 0x11, 0x11, 0x0F, 0x00],
        'e' => [0x00, 0x00, 0x0E, 0x11, 0x1F, 0x10, 0x0E, 0x00],
        'f' => [0x06, 0x09, 0x08, 0x1C, 0x08, 0x08, 0x08, 0x00],
        'g' => [0x00, 0x00, 0x0F, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        'h' => [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11, 0x00],
        'i' => [0x04, 0x00, 0x0C, 0x04, 0x04, 0x04, 0x0E, 0x00],
        'j' => [0x02, 0x00, 0x06, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'k' => [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12, 0x00],
        // A hooked l, so "l1" and "11" differ.
        'l' => [0x08, 0x08, 0x08, 0x08, 0x08, 0x09, 0x06, 0x00],
        'm' => [0x00, 0x00, 0x1A, 0x15, 0x15, 0x11, 0x11, 0x00],
        'n' => [0x00, 0x00, 0x16, 0x19, 0x11, 0x11, 0x11, 0x00],
        'o' => [0x00, 0x00, 0x0E, 0x11, 0x11, 0x11, 0x0E, 0x00],
        'p' => [0x00, 0x00, 0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10],
        'q' => [0x00, 0x00, 0x0F, 0x11, 0x11, 0x0F, 0x01, 0x01],
        'r' => [0x00, 0x00, 0x16, 0x19, 0x10, 0x10, 0x10, 0x00],
        's' => [0x00, 0x00, 0x0E, 0x10, 0x0E, 0x01, 0x1E, 0x00],
        't' => [0x08, 0x08, 0x1C, 0x08, 0x08, 0x09, 0x06, 0x00],
        'u' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x13, 0x0D, 0x00],
        'v' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x0A, 0x04, 0x00],
        'w' => [0x00, 0x00, 0x11, 0x11, 0x15, 0x15, 0x0A, 0x00],
        'x' => [0x00, 0x00, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x00],
        'y' => [0x00, 0x00, 0x11, 0x11, 0x11, 0x0F, 0x01, 0x0E],
        'z' => [0x00, 0x00, 0x1F, 0x02, 0x04, 0x08, 0x1F, 0x00],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C, 0x00],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08, 0x00],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02, 0x00],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08, 0x00],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00, 0x00],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F, 0x00],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03, 0x00],
        '°' => [0x0C, 0x12, 0x12, 0x0C, 0x00, 0x00, 0x00, 0x00],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E, 0x00],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E, 0x00],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x00, 0x04, 0x00],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_axis_steps_are_round_and_cover_the_max() {
        assert_eq!(nice_axis(14.59, 6), (5.0, 15.0));
        assert_eq!(nice_axis(0.0, 6), (0.2, 1.0));
        let (step, top) = nice_axis(0.3, 6);
        assert!((step - 0.05).abs() < 1e-12 && (top - 0.3).abs() < 1e-9);
        assert_eq!(decimals_for(5.0), 0);
        assert_eq!(decimals_for(0.05), 2);
        assert_eq!(decimals_for(0.2), 1);
    }

    #[test]
    fn every_listed_character_has_its_own_glyph() {
        let unknown = glyph('\u{1F600}');
        for c in ('0'..='9')
            .chain('A'..='Z')
            .chain('a'..='z')
            .chain(".,-+():/_%°=[]".chars())
        {
            assert_ne!(glyph(c), unknown, "{c:?} falls back to '?'");
            assert!(
                glyph(c).iter().all(|r| r & !0x1F == 0),
                "{c:?} is wider than 5"
            );
        }
    }

    #[test]
    fn text_width_matches_drawn_pixels() {
        let mut c = Canvas::new(200, 40);
        c.text(10, 10, "H-H", BLACK);
        let xs: Vec<u32> = c
            .img
            .enumerate_pixels()
            .filter(|p| p.2 .0 == BLACK)
            .map(|p| p.0)
            .collect();
        let (lo, hi) = (*xs.iter().min().unwrap(), *xs.iter().max().unwrap());
        assert_eq!((lo, hi - lo + 1), (10, text_width("H-H") as u32));
    }
}
