//! Error type shared by every module of the crate.
//!
//! Pooling code runs on user data (feature maps from real networks, codebooks
//! loaded from disk), so malformed input must surface as a readable error and
//! never as a panic.

use thiserror::Error;

/// Everything that can go wrong in `vpr-pool`.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum PoolError {
    /// Two arrays that must agree in some dimension do not.
    #[error("shape mismatch in {context}: expected {expected}, got {got}")]
    Shape {
        context: &'static str,
        expected: String,
        got: String,
    },
    /// A parameter is outside its valid range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Input data contains NaN or infinity where finite values are required.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// A pooling method was asked to run without an input it requires.
    #[error("{method} needs {what}")]
    MissingInput {
        method: &'static str,
        what: &'static str,
    },
    /// A k-means, PCA or product failed (bad shapes, non-finite data, ...).
    #[error(transparent)]
    Linalg(#[from] vpr_linalg::LinalgError),
    /// A pooling specification string could not be parsed.
    #[error("cannot parse pooling method {input:?}: {reason}")]
    Parse { input: String, reason: String },
}

/// Crate-wide result alias.
pub type Result<T> = std::result::Result<T, PoolError>;

/// Builds a [`PoolError::Shape`] from anything displayable.
pub(crate) fn shape_err(
    context: &'static str,
    expected: impl std::fmt::Display,
    got: impl std::fmt::Display,
) -> PoolError {
    PoolError::Shape {
        context,
        expected: expected.to_string(),
        got: got.to_string(),
    }
}
