//! Errors of the evaluation layer: a dataset problem (naming the file) or an inconsistent input.

/// Everything that can go wrong evaluating rankings.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Dataset(#[from] vpr_dataset::DatasetError),
    #[error(transparent)]
    Geo(#[from] vpr_geo::GeoError),
    #[error("invalid input: {0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, EvalError>;
