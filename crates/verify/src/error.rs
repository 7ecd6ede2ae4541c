//! Errors of the verification core. Degenerate or malformed input is always an error value,
//! never a panic.

/// Why a match / fit / verification could not be done.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum VerifyError {
    /// Fewer correspondences (or descriptors) than the estimator needs.
    #[error("need at least {needed} correspondences, got {got}")]
    TooFewPoints { needed: usize, got: usize },
    /// Array shapes disagree (descriptor dimensions, keypoint counts, weights).
    #[error("shape mismatch: {0}")]
    Shape(String),
    /// NaN or infinite coordinates, descriptors or weights.
    #[error("non-finite input: {0}")]
    NonFinite(&'static str),
    /// The points do not determine a model (coincident, collinear, rank deficient).
    #[error("degenerate configuration: {0}")]
    Degenerate(&'static str),
    /// RANSAC drew no non-degenerate sample / found no model at all.
    #[error("no model found after {iterations} iterations (every sample was degenerate)")]
    NoModel { iterations: usize },
    /// A configuration value is out of range.
    #[error("invalid configuration: {0}")]
    Config(String),
}
