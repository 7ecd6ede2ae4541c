//! Pooling mathematics for visual place recognition, after the SPVP paper
//! (Spatial Pyramid VLAD Pooling): local CNN features of an image are
//! aggregated into one global descriptor whose dot product ranks database
//! images.
//!
//! * [`kmeans`]: visual-word codebooks (k-means++ + parallel Lloyd).
//! * [`pca`]: PCA / PCA-whitening, for 40-D local features and for VLADs.
//! * [`local`]: DELF-style selection of local features from a dense map.
//! * [`methods`]: MAC, SPoC, GeM, R-MAC, BoW, VLAD, NetVLAD-soft, MOP and
//!   SPVP, plus [`PoolingMethod`] to name them by string.
//! * [`linalg`]: the symmetric eigensolver and blocked products behind them.

pub mod bench;
pub mod error;
pub mod kmeans;
pub mod linalg;
pub mod local;
pub mod methods;
pub mod model;
mod nearest;
pub mod pca;
pub mod pipeline;

pub use error::{PoolError, Result};
pub use kmeans::{Codebook, IterationReport, KMeansConfig};
pub use local::{l2_normalize, l2_normalize_rows, select_top_k, LocalFeatures, ScoreSource, SelectConfig};
pub use methods::{PoolInput, PoolingMethod};
pub use pca::{Pca, PcaConfig, PcaSolver, WhitenEps};

#[cfg(test)]
mod tests;
