//! `lieposenet report`: the paper's figures as PNG files, drawn from the trainers' metrics.json.
//!
//! * Fig. 4 (`fig4_rotation_vs_epoch.png`): median rotation error (°) against epoch, one coloured
//!   polyline with markers per run and a legend of run names.
//! * Fig. 3 (`fig3_errors_at_epoch.png`): bars of each run's median rotation error (left panel)
//!   and median translation error (right panel, same width) at one epoch.
//!
//! Each figure is also written as SVG beside its PNG. Drawn with `plotters`: PNG through its
//! bitmap backend with the font shipped in `src/report/fonts` (so it looks the same on every machine),
//! SVG through its SVG backend. Lines, markers and bars are drawn without anti-aliasing, so
//! run `i` is exactly `PALETTE[i % 10]` in the PNG (the tests count those pixels).

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use super::error::{ReportError, Result};
use super::plot::{figure_font, plot_err, FAMILY};
use crate::run::metrics_file::{MetricsFile, METRICS_FILE};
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
/// seeds ([`super::seeds`]) the epochs hold the means and `band` the rotation error's
/// `(epoch, mean − std, mean + std)`.
#[derive(Debug, Clone, PartialEq)]
pub struct RunMetrics {
    pub name: String,
    pub epochs: Vec<EpochPoint>,
    pub band: Vec<(usize, f64, f64)>,
}

/// Colour of the constant predictor's line in Fig. 4.
pub(crate) const CONSTANT_COLOUR: [u8; 3] = [90, 90, 90];

/// The lines to draw and the constant predictor's `(median m, median °)`, if recorded.
type Merged = (Vec<RunMetrics>, Option<(f64, f64)>);

/// Runs of one configuration (differing only in seed) become one line: the mean per epoch,
/// with a ±1 std band for rotation. Single runs stay as they are.
fn merge_seeds(runs: &[PathBuf], single: Vec<RunMetrics>) -> Result<Merged> {
    let groups = super::seeds::load_groups(runs)?;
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
        return Err(ReportError::NoRuns);
    }
    if bar_epoch == 0 {
        return Err(ReportError::BarEpochZero);
    }
    let metrics = runs
        .iter()
        .map(|r| load_run(r))
        .collect::<Result<Vec<_>>>()?;
    let (metrics, constant) = merge_seeds(runs, metrics)?;
    fs::create_dir_all(out).map_err(|source| ReportError::OutputFolder {
        path: out.to_path_buf(),
        source,
    })?;

    let fig4_png = out.join(FIG4_FILE);
    let cr = constant.map(|c| c.1);
    let fig4_svg = write_figure(
        &fig4_png,
        (1000, FIG_HEIGHT),
        |a| fig4(a, &metrics, cr, &fig4_png),
        |a| fig4(a, &metrics, cr, &fig4_png),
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
    let fig3_png = out.join(FIG3_FILE);
    let width = (2 * (150 + 130 * bars.len() as u32)).max(900);
    let fig3_svg = write_figure(
        &fig3_png,
        (width, FIG_HEIGHT),
        |a| fig3(a, &bars, bar_epoch, &fig3_png),
        |a| fig3(a, &bars, bar_epoch, &fig3_png),
    )?;
    let mut files = vec![fig4_png, fig3_png, fig4_svg, fig3_svg];
    // lie-full runs evaluated with `eval --uncertainty`: reliability and sparsification (SVG).
    files.extend(super::uncertainty_figures::figures(runs, out)?);
    Ok(files)
}

/// Reads and checks RUN/metrics.json.
pub fn load_run(run: &Path) -> Result<RunMetrics> {
    let m = MetricsFile::read(run)?;
    let file = run.join(METRICS_FILE);
    let mut epochs: Vec<EpochPoint> = m
        .epochs
        .iter()
        .map(|e| {
            let (t, r) = e.medians();
            EpochPoint {
                epoch: e.epoch,
                median_t_m: t,
                median_r_deg: r,
            }
        })
        .collect();
    if epochs.is_empty() {
        return Err(ReportError::NoEpochs { file });
    }
    epochs.sort_by_key(|e| e.epoch);
    if let Some(w) = epochs.windows(2).find(|w| w[0].epoch == w[1].epoch) {
        return Err(ReportError::EpochTwice {
            file,
            epoch: w[0].epoch,
        });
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

fn write_png_atomic(img: &RgbImage, path: &Path) -> Result<()> {
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|source| ReportError::Encode {
            path: path.to_path_buf(),
            source,
        })?;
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
        ReportError::Write {
            path: path.to_path_buf(),
            reason: e,
        }
    })
}

// ---------------------------------------------------------------------------------------------
// Figures (plotters: PNG through its bitmap backend with the shipped font, and SVG)
// ---------------------------------------------------------------------------------------------

fn run_color(i: usize) -> plotters::style::RGBColor {
    let [r, g, b] = PALETTE[i % PALETTE.len()];
    plotters::style::RGBColor(r, g, b)
}

/// Names longer than [`MAX_NAME`] are cut with "..", so one long folder name cannot crowd the
/// figure.
fn short(name: &str) -> String {
    if name.chars().count() <= MAX_NAME {
        return name.to_string();
    }
    let head: String = name.chars().take(MAX_NAME - 2).collect();
    format!("{head}..")
}

/// Draws `draw` into an RGB buffer of `size` and writes it as PNG (atomically), and the same
/// figure as SVG beside it.
fn write_figure(
    png: &Path,
    size: (u32, u32),
    draw: impl Fn(
        &plotters::drawing::DrawingArea<plotters::prelude::BitMapBackend, plotters::coord::Shift>,
    ) -> Result<()>,
    draw_svg: impl Fn(
        &plotters::drawing::DrawingArea<plotters::prelude::SVGBackend, plotters::coord::Shift>,
    ) -> Result<()>,
) -> Result<PathBuf> {
    use plotters::prelude::*;
    figure_font()?;
    let mut buf = vec![255u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        draw(&root)?;
        root.present().map_err(plot_err(png))?;
    }
    let img = RgbImage::from_raw(size.0, size.1, buf).ok_or_else(|| ReportError::FigureBuffer {
        path: png.to_path_buf(),
    })?;
    write_png_atomic(&img, png)?;
    let svg = png.with_extension("svg");
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_svg(&root)?;
        root.present().map_err(plot_err(&svg))?;
    }
    Ok(svg)
}

/// Fig. 4's chart: epochs on x, degrees on y.
type Fig4Chart<'a, DB> = plotters::chart::ChartContext<
    'a,
    DB,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::types::RangedCoordf64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// Fig. 4: median rotation error against epoch, one line with markers per run (a ±1 std band
/// behind a group of seeds), and the constant predictor's error as a dashed grey line.
fn fig4<DB: plotters::prelude::DrawingBackend>(
    root: &plotters::drawing::DrawingArea<DB, plotters::coord::Shift>,
    runs: &[RunMetrics],
    constant_r: Option<f64>,
    file: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    root.fill(&WHITE).map_err(plot_err(file))?;
    let ((x_lo, x_hi), y_max) = fig4_extent(runs, constant_r);
    let (y_step, y_top) = nice_axis(y_max, 6);
    let dec = decimals_for(y_step);
    let mut ch = ChartBuilder::on(root)
        .caption("Median rotation error (°) against epoch", (FAMILY, 22))
        .margin(16)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x_lo..x_hi, 0.0..y_top)
        .map_err(plot_err(file))?;
    ch.configure_mesh()
        .x_desc("Epoch")
        .y_desc("Median rotation error (°)")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.dec$}"))
        .label_style((FAMILY, 15))
        .axis_desc_style((FAMILY, 16))
        .light_line_style(WHITE)
        .draw()
        .map_err(plot_err(file))?;
    // Bands first, so every line stays on top.
    fig4_bands(&mut ch, runs, file)?;
    if let Some(r) = constant_r {
        fig4_constant(&mut ch, r, (x_lo, x_hi), file)?;
    }
    for (i, run) in runs.iter().enumerate() {
        fig4_run(&mut ch, i, run, file)?;
    }
    ch.configure_series_labels()
        .position(SeriesLabelPosition::MiddleRight)
        .label_font((FAMILY, 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err(file))?;
    Ok(())
}

/// Fig. 4's x range (the runs' epochs, widened by one each side when there is only one) and
/// the largest value it shows.
fn fig4_extent(runs: &[RunMetrics], constant_r: Option<f64>) -> ((f64, f64), f64) {
    let lo = runs.iter().map(|r| r.epochs[0].epoch).min().unwrap_or(1);
    let hi = runs
        .iter()
        .map(|r| r.epochs.last().map_or(1, |e| e.epoch))
        .max()
        .unwrap_or(1);
    let x = if lo == hi {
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
    (x, y_max)
}

/// The ±1 std bands of the seed groups, each a light tint of its run's colour.
fn fig4_bands<DB: plotters::prelude::DrawingBackend>(
    ch: &mut Fig4Chart<'_, DB>,
    runs: &[RunMetrics],
    file: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    for (i, run) in runs.iter().enumerate() {
        if run.band.len() < 2 {
            continue;
        }
        let c = run_color(i);
        let tint = RGBColor(
            (c.0 as u32 * 3 / 10 + 255 * 7 / 10) as u8,
            (c.1 as u32 * 3 / 10 + 255 * 7 / 10) as u8,
            (c.2 as u32 * 3 / 10 + 255 * 7 / 10) as u8,
        );
        let outline: Vec<(f64, f64)> = run
            .band
            .iter()
            .map(|b| (b.0 as f64, b.2))
            .chain(run.band.iter().rev().map(|b| (b.0 as f64, b.1.max(0.0))))
            .collect();
        ch.draw_series(std::iter::once(Polygon::new(outline, tint.filled())))
            .map_err(plot_err(file))?;
    }
    Ok(())
}

/// The constant predictor's error `r` as a dashed grey line across `x`, with its legend entry.
fn fig4_constant<DB: plotters::prelude::DrawingBackend>(
    ch: &mut Fig4Chart<'_, DB>,
    r: f64,
    (x_lo, x_hi): (f64, f64),
    file: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    let grey = RGBColor(CONSTANT_COLOUR[0], CONSTANT_COLOUR[1], CONSTANT_COLOUR[2]);
    // Dashes of a twentieth of the axis.
    let step = (x_hi - x_lo) / 40.0;
    let dashes = (0..20).map(|k| {
        let a = x_lo + 2.0 * k as f64 * step;
        PathElement::new([(a, r), ((a + step).min(x_hi), r)], grey.stroke_width(3))
    });
    ch.draw_series(dashes)
        .map_err(plot_err(file))?
        .label("constant predictor")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], grey.stroke_width(3)));
    Ok(())
}

/// Run `i`'s line (broken where a value is missing) and markers, with its legend entry.
fn fig4_run<DB: plotters::prelude::DrawingBackend>(
    ch: &mut Fig4Chart<'_, DB>,
    i: usize,
    run: &RunMetrics,
    file: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    let col = run_color(i);
    // A missing (null) value breaks the line instead of bridging the gap.
    let mut pieces: Vec<Vec<(f64, f64)>> = vec![vec![]];
    for e in &run.epochs {
        match e.median_r_deg {
            Some(r) => pieces
                .last_mut()
                .expect("one piece")
                .push((e.epoch as f64, r)),
            None => pieces.push(vec![]),
        }
    }
    for p in pieces.iter().filter(|p| p.len() > 1) {
        ch.draw_series(LineSeries::new(p.clone(), col.stroke_width(3)))
            .map_err(plot_err(file))?;
    }
    let points: Vec<(f64, f64)> = pieces.into_iter().flatten().collect();
    // Marker shapes cycle too, so colour-blind readers and runs past the tenth still tell
    // the lines apart.
    let anno = match i % 3 {
        0 => ch.draw_series(points.iter().map(|&p| Circle::new(p, 5, col.filled()))),
        1 => ch.draw_series(
            points
                .iter()
                .map(|&p| TriangleMarker::new(p, 7, col.filled())),
        ),
        _ => ch.draw_series(
            points
                .iter()
                .map(|&p| Cross::new(p, 5, col.stroke_width(3))),
        ),
    };
    anno.map_err(plot_err(file))?
        .label(short(&run.name))
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(3)));
    Ok(())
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
fn fig3<DB: plotters::prelude::DrawingBackend>(
    root: &plotters::drawing::DrawingArea<DB, plotters::coord::Shift>,
    runs: &[RunMetrics],
    want: usize,
    file: &Path,
) -> Result<()> {
    use plotters::prelude::*;
    root.fill(&WHITE).map_err(plot_err(file))?;
    let root = root
        .titled(&format!("Median errors at epoch {want}"), (FAMILY, 22))
        .map_err(plot_err(file))?;
    let points: Vec<&EpochPoint> = runs.iter().map(|r| bar_point(r, want)).collect();
    let labels: Vec<String> = runs
        .iter()
        .zip(&points)
        .map(|(r, p)| {
            let name = short(&r.name);
            if p.epoch != want {
                format!("{name} (epoch {})", p.epoch)
            } else {
                name
            }
        })
        .collect();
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
    let n = runs.len();
    for (area, (name, y_title, get, decimals)) in root.split_evenly((1, 2)).iter().zip(panels) {
        let values: Vec<Option<f64>> = points.iter().map(|p| get(p)).collect();
        // Headroom above the tallest bar for its value label.
        let y_max = values.iter().flatten().fold(0.0, |m: f64, v| m.max(*v)) * 1.12;
        let (step, top) = nice_axis(y_max, 6);
        let dec = decimals_for(step);
        let mut ch = ChartBuilder::on(area)
            .caption(name, (FAMILY, 18))
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d((0..n.saturating_sub(1)).into_segmented(), 0.0..top)
            .map_err(plot_err(file))?;
        let labels = &labels;
        ch.configure_mesh()
            .disable_x_mesh()
            .light_line_style(WHITE)
            .y_desc(y_title)
            .y_label_formatter(&|v| format!("{v:.dec$}"))
            .x_labels(n + 1)
            .x_label_formatter(&|v| match v {
                SegmentValue::CenterOf(i) if *i < n => labels[*i].clone(),
                _ => String::new(),
            })
            .label_style((FAMILY, 14))
            .axis_desc_style((FAMILY, 16))
            .draw()
            .map_err(plot_err(file))?;
        for (i, v) in values.iter().enumerate() {
            let at = SegmentValue::CenterOf(i);
            match v {
                Some(v) => {
                    let mut bar = Rectangle::new(
                        [
                            (SegmentValue::Exact(i), 0.0),
                            (SegmentValue::Exact(i + 1), *v),
                        ],
                        run_color(i).filled(),
                    );
                    bar.set_margin(0, 0, 14, 14);
                    ch.draw_series(std::iter::once(bar))
                        .map_err(plot_err(file))?;
                    let style = TextStyle::from((FAMILY, 15).into_font()).pos(
                        plotters::style::text_anchor::Pos::new(
                            plotters::style::text_anchor::HPos::Center,
                            plotters::style::text_anchor::VPos::Bottom,
                        ),
                    );
                    ch.draw_series(std::iter::once(Text::new(
                        format!("{v:.decimals$}"),
                        (at, *v),
                        style,
                    )))
                    .map_err(plot_err(file))?;
                }
                None => {
                    ch.draw_series(std::iter::once(Text::new(
                        "n/a".to_string(),
                        (at, top * 0.05),
                        (FAMILY, 15).into_font(),
                    )))
                    .map_err(plot_err(file))?;
                }
            }
        }
    }
    Ok(())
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
    fn the_shipped_font_loads_and_long_names_are_cut() {
        figure_font().unwrap();
        assert_eq!(short("abc"), "abc");
        let long = "x".repeat(40);
        assert_eq!(short(&long).chars().count(), MAX_NAME);
        assert!(short(&long).ends_with(".."));
    }
}
