//! What every figure shares: the shipped font and the error of a failed drawing.

use super::error::{ReportError, Result};
use std::path::Path;

/// The figures' font, DejaVu Sans Mono (`src/report/fonts`, its licence beside it): shipped so a PNG
/// looks the same on every machine. SVG files name the family and leave drawing to the viewer.
static FONT: &[u8] = include_bytes!("fonts/DejaVuSansMono.ttf");
/// The family name every figure asks for (and the one [`FONT`] is registered under).
pub(crate) const FAMILY: &str = "sans-serif";

/// Registers [`FONT`] with plotters once; every figure calls this before drawing text.
pub(crate) fn figure_font() -> Result<()> {
    use std::sync::OnceLock;
    static OK: OnceLock<bool> = OnceLock::new();
    let ok = *OK.get_or_init(|| {
        plotters::style::register_font(FAMILY, plotters::style::FontStyle::Normal, FONT).is_ok()
    });
    if !ok {
        return Err(ReportError::Font);
    }
    Ok(())
}

pub(crate) fn plot_err<E: std::fmt::Debug>(what: &Path) -> impl FnOnce(E) -> ReportError + '_ {
    move |e| ReportError::Draw {
        path: what.to_path_buf(),
        reason: format!("{e:?}"),
    }
}
