//! Pooling for visual place recognition, after the SPVP paper (Spatial Pyramid VLAD Pooling):
//! the local CNN features of an image are aggregated into one global descriptor whose dot
//! product ranks database images.
//!
//! * [`methods`]: MAC, SPoC, GeM, R-MAC, BoW, VLAD, NetVLAD-soft, MOP and SPVP, plus
//!   [`PoolingMethod`] to name them by string.
//! * [`pipeline`]: a whole description pipeline named by one string, and the named presets.
//! * [`model`]: the trained pipeline as one self-describing, checksummed file.
//!
//! Codebooks (k-means) and PCA come from `vpr_linalg`, the local-feature type from `vpr_core`.

pub mod error;
pub mod local;
pub mod methods;
pub mod model;
pub mod pipeline;
pub mod pooled;
pub mod train;

pub use error::{PoolError, Result};
pub use local::{l2_normalize, l2_normalize_rows, LocalFeatures};
pub use methods::{PoolInput, PoolingMethod};
pub use train::{train, FeatureSource, TrainConfig, TrainEvent};
pub use vpr_linalg::{Codebook, IterationReport, KMeansConfig, Pca, PcaConfig, PcaSolver, WhitenEps};

#[cfg(test)]
mod tests;
