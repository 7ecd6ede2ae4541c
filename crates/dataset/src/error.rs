//! Errors of dataset import. Input problems always name the file (and line or record where one
//! exists) so that a user can fix a malformed dataset without a debugger.

use std::path::{Path, PathBuf};

/// Everything that can go wrong importing a dataset or computing its ground truth.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// A problem at a known place in a file (`line` is 1-based; 0 when not line-oriented).
    #[error("{path}{}: {msg}", if *line > 0 { format!(":{line}") } else { String::new() })]
    Parse { path: PathBuf, line: u64, msg: String },
    #[error("{path}: {msg}")]
    Format { path: PathBuf, msg: String },
    #[error("invalid input: {0}")]
    Invalid(String),
    #[error(transparent)]
    Geo(#[from] vpr_geo::GeoError),
}

pub type Result<T> = std::result::Result<T, DatasetError>;

impl DatasetError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DatasetError::Io { path: path.to_path_buf(), source }
    }
    pub fn parse(path: &Path, line: u64, msg: impl Into<String>) -> Self {
        DatasetError::Parse { path: path.to_path_buf(), line, msg: msg.into() }
    }
    pub fn format(path: &Path, msg: impl Into<String>) -> Self {
        DatasetError::Format { path: path.to_path_buf(), msg: msg.into() }
    }
}
