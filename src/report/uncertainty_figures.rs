//! Figures of `report`: reliability diagram and sparsification curves, SVG through plotters.

use super::error::{ReportError, Result};
use super::plot::{figure_font, plot_err};
use crate::uncertainty::{Summary, SUMMARY_FILE};
use std::path::{Path, PathBuf};

/// Observed against nominal coverage (6-D, ρ, φ; calibrated 6-D when stored) with the diagonal.
pub(crate) fn reliability_svg(s: &Summary, file: &Path) -> Result<()> {
    use plotters::prelude::*;
    figure_font()?;
    let root = SVGBackend::new(file, (560, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(file))?;
    let mut ch = ChartBuilder::on(&root)
        .caption(
            format!("Reliability: {} ({} frames)", s.title, s.frames),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..1.0f64, 0.0..1.0f64)
        .map_err(plot_err(file))?;
    ch.configure_mesh()
        .x_desc("nominal coverage p")
        .y_desc("observed share inside the p-region")
        .draw()
        .map_err(plot_err(file))?;
    ch.draw_series(LineSeries::new([(0.0, 0.0), (1.0, 1.0)], BLACK.mix(0.4)))
        .map_err(plot_err(file))?
        .label("ideal")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.mix(0.4)));
    let mut series: Vec<(&str, &Vec<f64>, RGBColor)> = vec![
        ("6-D (χ²₆)", &s.coverage[0], RGBColor(31, 119, 180)),
        ("ρ block (χ²₃)", &s.coverage[1], RGBColor(44, 160, 44)),
        ("φ block (χ²₃)", &s.coverage[2], RGBColor(214, 39, 40)),
    ];
    if let Some(c) = &s.coverage_calibrated {
        series.push(("6-D calibrated", &c[0], RGBColor(255, 127, 14)));
    }
    for (name, cov, col) in series {
        let pts: Vec<(f64, f64)> = s.levels.iter().copied().zip(cov.iter().copied()).collect();
        ch.draw_series(LineSeries::new(pts.clone(), col.stroke_width(2)))
            .map_err(plot_err(file))?
            .label(name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
        ch.draw_series(pts.into_iter().map(|p| Circle::new(p, 4, col.filled())))
            .map_err(plot_err(file))?;
    }
    legend(&mut ch, SeriesLabelPosition::LowerRight, file)?;
    root.present().map_err(plot_err(file))?;
    Ok(())
}

/// The series' legend at `pos`, on a translucent white box with a black border.
fn legend<'a, DB, CT>(
    ch: &mut plotters::chart::ChartContext<'a, DB, CT>,
    pos: plotters::chart::SeriesLabelPosition,
    file: &Path,
) -> Result<()>
where
    DB: plotters::prelude::DrawingBackend + 'a,
    CT: plotters::coord::CoordTranslate,
{
    use plotters::prelude::*;
    ch.configure_series_labels()
        .position(pos)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(plot_err(file))?;
    Ok(())
}

/// Median error of the most-certain share of frames, by predicted spread and by the oracle,
/// translation and rotation side by side, with the constant predictor's median as a line.
pub(crate) fn sparsification_svg(s: &Summary, file: &Path) -> Result<()> {
    use plotters::prelude::*;
    figure_font()?;
    let root = SVGBackend::new(file, (1000, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err(file))?;
    let panels = root.split_evenly((1, 2));
    let parts = [
        (
            "translation",
            "median error (m)",
            &s.sparse_t,
            s.constant.0,
            s.ause_t,
        ),
        (
            "rotation",
            "median error (°)",
            &s.sparse_r,
            s.constant.1,
            s.ause_r,
        ),
    ];
    for (area, (what, ylab, (curve, oracle), constant, ause)) in panels.iter().zip(parts) {
        let ymax = curve
            .iter()
            .chain(oracle.iter())
            .chain([&constant])
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0, f64::max)
            * 1.1;
        let mut ch = ChartBuilder::on(area)
            .caption(
                format!("Sparsification, {what} (AUSE {ause:.3})"),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..100.0f64, 0.0..ymax.max(1e-9))
            .map_err(plot_err(file))?;
        ch.configure_mesh()
            .x_desc("most certain frames kept (%)")
            .y_desc(ylab)
            .draw()
            .map_err(plot_err(file))?;
        let xs: Vec<f64> = s.kept.iter().map(|k| 100.0 * k).collect();
        let lines = [
            ("by predicted spread", curve, RGBColor(31, 119, 180)),
            ("oracle (by true error)", oracle, RGBColor(44, 160, 44)),
        ];
        for (name, ys, col) in lines {
            ch.draw_series(LineSeries::new(
                xs.iter().copied().zip(ys.iter().copied()),
                col.stroke_width(2),
            ))
            .map_err(plot_err(file))?
            .label(name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], col.stroke_width(2)));
        }
        ch.draw_series(LineSeries::new(
            [(0.0, constant), (100.0, constant)],
            BLACK.mix(0.5),
        ))
        .map_err(plot_err(file))?
        .label("constant mean-pose predictor")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.mix(0.5)));
        legend(&mut ch, SeriesLabelPosition::LowerLeft, file)?;
    }
    root.present().map_err(plot_err(file))?;
    Ok(())
}

/// For each run folder holding `uncertainty.json`: `OUT/reliability-RUN.svg` and
/// `OUT/sparsification-RUN.svg`. Runs without it are skipped.
pub fn figures(runs: &[PathBuf], out: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for run in runs {
        let f = run.join(SUMMARY_FILE);
        if !f.exists() {
            continue;
        }
        let text = std::fs::read_to_string(&f).map_err(|reason| ReportError::ReadSummary {
            path: f.clone(),
            reason,
        })?;
        let s: Summary = serde_json::from_str(&text).map_err(|reason| ReportError::BadSummary {
            path: f.clone(),
            reason,
        })?;
        let name = run
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| "run".into());
        let rel = out.join(format!("reliability-{name}.svg"));
        reliability_svg(&s, &rel)?;
        let sp = out.join(format!("sparsification-{name}.svg"));
        sparsification_svg(&s, &sp)?;
        files.extend([rel, sp]);
    }
    Ok(files)
}
