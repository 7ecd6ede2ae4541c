//! The local features pooling consumes (the type lives in `vpr_core`, below every stage, so
//! pooling does not depend on the backbone that produces them).

pub use vpr_core::{l2_normalize, l2_normalize_rows, LocalFeatures};

use crate::error::{PoolError, Result};

/// Check a feature set before pooling it (its fields are public).
pub(crate) fn validate(f: &LocalFeatures) -> Result<()> {
    f.validate().map_err(PoolError::InvalidArgument)
}
