//! Nearest-centroid search, the inner loop of both k-means training and
//! every codebook-based pooling method (BoW, VLAD, SPVP, MOP).
//!
//! Squared distances are expanded as `||x||^2 - 2 x·c + ||c||^2` so the
//! expensive part becomes one matrix product per block of rows. Blocks of
//! [`CHUNK_ROWS`] rows are processed by rayon tasks; each task owns a
//! `CHUNK_ROWS x K` scratch matrix, so memory stays bounded no matter how many
//! points are searched (an `N x K` matrix for all `N` is never formed); inside
//! a task the product is taken [`SUB_ROWS`] rows at a time so its output is
//! still in cache when the argmin scan reads it.

use ndarray::{Array2, ArrayView2, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::error::{shape_err, LinalgError, Result};

/// Rows per parallel task (a `CHUNK_ROWS x K` f32 scratch matrix per task:
/// 8 MiB at K = 256).
pub const CHUNK_ROWS: usize = 8192;

/// Rows per matrix product inside a task: 1024 x K f32 is 1 MiB at K = 256,
/// small enough to still be in cache when the argmin scan reads it back.
const SUB_ROWS: usize = 1024;

/// Centroids prepared for repeated nearest-neighbour queries: transposed
/// (`D x K`, so the product is a plain `X · C^T`) with cached squared norms.
#[derive(Debug, Clone)]
pub struct NearestCentroids {
    ct: Array2<f32>,
    sq_norms: Vec<f32>,
}

impl NearestCentroids {
    pub fn new(centroids: ArrayView2<f32>) -> Self {
        let ct = centroids.t().as_standard_layout().into_owned();
        let sq_norms = centroids
            .rows()
            .into_iter()
            .map(|r| r.dot(&r))
            .collect();
        Self { ct, sq_norms }
    }

    pub fn k(&self) -> usize {
        self.sq_norms.len()
    }

    pub fn dim(&self) -> usize {
        self.ct.nrows()
    }

    /// Nearest centroid, its squared distance and the squared distance to
    /// the second-nearest centroid (`f32::INFINITY` when `K = 1`) of every
    /// row of `x` (one block, single-threaded). `scratch` is reused between
    /// calls. The second distance lets k-means skip points that cannot
    /// change word (see `kmeans`).
    pub fn search_block(
        &self,
        x: ArrayView2<f32>,
        scratch: &mut Vec<f32>,
        idx: &mut [u32],
        dist: &mut [f32],
        mut second: Option<&mut [f32]>,
    ) -> Result<()> {
        // Sub-blocks keep the distance scratch (SUB_ROWS x K) in L2 cache
        // between the product and the argmin scan.
        for (b, sub) in x.axis_chunks_iter(Axis(0), SUB_ROWS).enumerate() {
            let r = b * SUB_ROWS..b * SUB_ROWS + sub.nrows();
            let sec = second.as_deref_mut().map(|s| &mut s[r.clone()]);
            self.search_sub_block(sub, scratch, &mut idx[r.clone()], &mut dist[r], sec)?;
        }
        Ok(())
    }

    fn search_sub_block(
        &self,
        x: ArrayView2<f32>,
        scratch: &mut Vec<f32>,
        idx: &mut [u32],
        dist: &mut [f32],
        mut second: Option<&mut [f32]>,
    ) -> Result<()> {
        let (n, k) = (x.nrows(), self.k());
        scratch.resize(n * k, 0.0);
        let mut dots = ArrayViewMut2::from_shape((n, k), &mut scratch[..n * k])
            .map_err(|e| LinalgError::InvalidArgument(format!("internal: distance scratch: {e}")))?;
        ndarray::linalg::general_mat_mul(1.0, &x, &self.ct, 0.0, &mut dots);
        for (i, (row, ds)) in x.rows().into_iter().zip(scratch.chunks_exact(k)).enumerate() {
            // Minimise ||c_k||² - 2 x·c_k; ||x||² is added back for distances.
            let mut best = 0usize;
            let mut best_val = f32::INFINITY;
            let mut second_val = f32::INFINITY;
            for (j, (&d, &c)) in ds.iter().zip(&self.sq_norms).enumerate() {
                let v = c - 2.0 * d;
                if v < second_val {
                    if v < best_val {
                        second_val = best_val;
                        best_val = v;
                        best = j;
                    } else {
                        second_val = v;
                    }
                }
            }
            let xsq = row.dot(&row);
            idx[i] = best as u32;
            dist[i] = (xsq + best_val).max(0.0);
            if let Some(sec) = second.as_deref_mut() {
                sec[i] = (xsq + second_val).max(0.0);
            }
        }
        Ok(())
    }

    /// Nearest centroid index and squared distance for every row of `x`,
    /// parallel over blocks of [`CHUNK_ROWS`] rows. Ties go to the lowest
    /// centroid index.
    pub fn search(&self, x: ArrayView2<f32>) -> Result<(Vec<u32>, Vec<f32>)> {
        if x.ncols() != self.dim() {
            return Err(shape_err(
                "nearest-centroid search",
                format!("{} columns (codebook dimension)", self.dim()),
                format!("{} columns", x.ncols()),
            ));
        }
        let n = x.nrows();
        let mut idx = vec![0u32; n];
        let mut dist = vec![0f32; n];
        if self.k() == 0 {
            return Err(LinalgError::InvalidArgument(
                "codebook has no centroids".into(),
            ));
        }
        x.axis_chunks_iter(Axis(0), CHUNK_ROWS)
            .into_par_iter()
            .zip(idx.par_chunks_mut(CHUNK_ROWS))
            .zip(dist.par_chunks_mut(CHUNK_ROWS))
            .try_for_each_init(Vec::new, |scratch, ((blk, ib), db)| self.search_block(blk, scratch, ib, db, None))?;
        Ok((idx, dist))
    }
}
