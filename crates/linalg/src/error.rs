//! Errors of the numeric routines: they run on user data, so bad input is an error, never a panic.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum LinalgError {
    /// Two arrays that must agree in some dimension do not.
    #[error("shape mismatch in {context}: expected {expected}, got {got}")]
    Shape { context: &'static str, expected: String, got: String },
    /// A parameter is outside its valid range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Input data contains NaN or infinity where finite values are required.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
}

pub type Result<T> = std::result::Result<T, LinalgError>;

/// Builds a [`LinalgError::Shape`] from anything displayable.
pub fn shape_err(context: &'static str, expected: impl std::fmt::Display, got: impl std::fmt::Display) -> LinalgError {
    LinalgError::Shape { context, expected: expected.to_string(), got: got.to_string() }
}
