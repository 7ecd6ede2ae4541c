//! Local features taken from a dense CNN feature map, DELF style.
//!
//! Every pooling method in [`crate::methods`] consumes such a set: descriptors plus the pixel
//! position of each one (the spatial methods, SPVP and MOP, need positions to split the image into
//! patches). The type and its selection live with the stage that produces them,
//! `vpr_backbone::local`; they are re-exported here so pooling code and its users name one type.

pub use vpr_backbone::local::{
    all_locations, l2_normalize, l2_normalize_rows, select_top_k, LocalFeatures, ScoreSource, SelectConfig, DEFAULT_TOP_K,
};

use crate::error::{PoolError, Result};

/// Check a feature set before pooling it (its fields are public).
pub(crate) fn validate(f: &LocalFeatures) -> Result<()> {
    f.validate().map_err(PoolError::InvalidArgument)
}
