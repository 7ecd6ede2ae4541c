//! Dense linear algebra for every stage of vpr, in one place.
//!
//! * [`gemm`]: f32 matrix products on the `gemm` crate (AVX-512 kernels, ~300 GFLOP/s on the
//!   2-core build machine) — the inner loop of search, k-means, PCA and pooling.
//! * [`dense`]: the symmetric eigensolver and blocked, deterministic ndarray products.
//! * [`pca`]: PCA / PCA-whitening (covariance, Gram and randomised routes).
//! * [`kmeans`]: seeded k-means++ + Lloyd with Hamerly pruning; the one k-means behind visual-word
//!   codebooks (pooling) and coarse / product quantisers (index).
//! * [`knn`]: exact inner-product k-nearest-neighbour search with the top-k fused into a
//!   register-tiled kernel (AVX-512 / AVX2 / portable), f32 or f16 databases — flat search.
//! * [`nearest`]: nearest-centroid assignment of many rows at once.
//! * [`procrustes`]: transposes and the orthogonal polar factor (OPQ's rotation update).
//! * [`random`]: seeded sampling (rows, Gaussian matrices).

pub mod dense;
pub mod error;
pub mod gemm;
pub mod kmeans;
pub mod knn;
pub mod nearest;
pub mod pca;
pub mod procrustes;
pub mod random;

pub use dense::{gram_tn_f64, orthonormalize_columns, par_matmul, par_matmul_tn, symmetric_eigen, SymmetricEigen};
pub use error::{LinalgError, Result};
pub use kmeans::{Codebook, IterationReport, KMeansConfig};
pub use nearest::NearestCentroids;
pub use pca::{Pca, PcaConfig, PcaSolver, WhitenEps};

#[cfg(test)]
mod tests;
