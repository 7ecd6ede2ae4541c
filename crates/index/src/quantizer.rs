//! Training the quantisers' codebooks with the workspace's one k-means (`vpr_linalg`).

use anyhow::{Context, Result};
use ndarray::ArrayView2;
use vpr_linalg::{Codebook, KMeansConfig};

/// k-means of row-major `data` (n x d) into `k` centroids (row-major k x d).
///
/// `max_points_per_centroid` subsamples the training set (coarse quantisers need cell shapes, not
/// every point); `spherical` keeps centroids at unit length (inner-product coarse quantisers).
pub(crate) fn kmeans(
    data: &[f32],
    d: usize,
    k: usize,
    iters: usize,
    seed: u64,
    max_points_per_centroid: Option<usize>,
    spherical: bool,
) -> Result<Vec<f32>> {
    anyhow::ensure!(d > 0 && data.len().is_multiple_of(d), "k-means data is not a multiple of the dimension {d}");
    let view = ArrayView2::from_shape((data.len() / d, d), data)?;
    let cfg = KMeansConfig { max_iters: iters, seed, max_points_per_centroid, spherical, tol: 1e-4, ..KMeansConfig::default() };
    let (cb, _) = Codebook::train(view, k, &cfg).with_context(|| format!("k-means of {} points into {k} centroids", data.len() / d))?;
    Ok(cb.centroids.into_raw_vec_and_offset().0)
}
