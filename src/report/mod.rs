//! What trained runs show: Table I ([`table()`]), the paper's figures ([`figures`]), runs grouped
//! by seed ([`seeds`]), and `eval --uncertainty` with its figures ([`uncertainty`],
//! `uncertainty_figures`). Above [`crate::run`], below the command line. Its functions fail
//! with [`ReportError`].

pub mod error;
pub mod figures;
mod image_novelty;
mod plot;
pub mod seeds;
pub mod table;
pub mod uncertainty;
mod uncertainty_figures;

pub use error::ReportError;
pub use figures::{
    load_run, report, EpochPoint, RunMetrics, FIG3_FILE, FIG4_FILE, FIG_HEIGHT, PALETTE,
};
pub use table::{table, EvalData};
