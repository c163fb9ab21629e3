//! Why an uncertainty computation or a stored term was refused.

/// The error of [`super::Calibration`] fits and of the novelty term's fit and load.
#[derive(Debug, thiserror::Error)]
pub enum UncertaintyError {
    /// Frames that cannot be fitted (too few, mismatched sizes, no error, …).
    #[error("{0}")]
    Fit(String),
    /// A term stored in a checkpoint that is malformed.
    #[error("{0}")]
    Stored(String),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
}

/// Results of this layer.
pub type Result<T, E = UncertaintyError> = std::result::Result<T, E>;
