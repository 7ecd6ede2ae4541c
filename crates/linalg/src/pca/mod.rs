//! Principal component analysis, optionally whitening.
//!
//! Used twice in the pipeline: DELF's 1024/2048-D activations are reduced to
//! 40-D before VLAD, and the paper reduces each pooled descriptor (10,240-D
//! VLAD up to 215,040-D SPVP) to 256-2048-D. The two cases have opposite
//! shapes, so the fit picks its route from the data ([`PcaSolver::Auto`]):
//!
//! * covariance (`d x d`) when `d` is below `n`; Gram (`n x n`, mapped back
//!   with `u = Xc^T v / sqrt(lambda)`) when `n` is below `d`. Either matrix is
//!   accumulated block by block in f32 GEMM into one buffer (f64 for the
//!   dense solver, f32 for the iterative one, which works in f32), never from a
//!   centred copy of X; its top-k eigenpairs come from a dense solver (side
//!   <= 1536) or a Chebyshev-filtered subspace iteration whose work is f32
//!   GEMM ([`eig`]), which stops when the captured variance has converged to
//!   ~1e-4 of the total (every leading component whose residual is small
//!   stays exact; on flat VLAD spectra the directions near the k-th, which
//!   carry almost the same variance, need not separate). Within ~1e-4 in
//!   explained variance of numpy's f64 `eigh`; the top eigenvalues to ~1e-5.
//! * randomised subspace iteration (Halko, Martinsson & Tropp) only when few
//!   components are wanted (`k <= min(n, d) / 64`): on VLAD-like spectra
//!   (flat, heavy-tailed) fixed-iteration randomised PCA — scikit-learn's
//!   `randomized_svd` included — misses the explained variance by ~1e-2 at
//!   2048 of 10,240 dimensions.
//! * [`Pca::fit_columns`] is the Gram route for data supplied a column block
//!   at a time (an SPVP training matrix kept as f16): peak memory about
//!   `8 n^2 + 4 n w + 4 k d` bytes besides the caller's storage.
//!
//! Everything is deterministic: the only randomness is seeded, reductions run
//! in a fixed order, and each component's sign is fixed so its
//! largest-magnitude entry is positive.

mod eig;
mod mat;
mod solve;
#[cfg(test)]
mod solve_tests;

use ndarray::{Array1, Array2, ArrayView2, Axis};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{shape_err, LinalgError, Result};

/// Regularisation added to each eigenvalue before whitening:
/// a component is scaled by `1 / sqrt(eigenvalue + eps)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum WhitenEps {
    /// `eps` is this absolute value.
    Absolute(f32),
    /// `eps` is this fraction of the largest eigenvalue, which makes the
    /// regularisation independent of the data's scale (raw activations and
    /// unit-norm VLADs differ by orders of magnitude).
    RelativeToLargest(f32),
}

impl Default for WhitenEps {
    /// `RelativeToLargest(1e-6)`: no direction gets more than 1000x the gain
    /// of the first one. This only bites on directions that carry essentially
    /// no variance (e.g. when fewer training vectors than output dimensions
    /// were available) and leaves genuine components untouched; stronger,
    /// accuracy-tuned shrinkage is the caller's choice.
    fn default() -> Self {
        WhitenEps::RelativeToLargest(1e-6)
    }
}

/// How [`Pca::fit_with`] computes the decomposition.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum PcaSolver {
    /// The cheaper exact route for the shape (covariance when `d < n`, Gram
    /// otherwise, by a flop model measured on the build machine); randomised
    /// only when `n_components <= min(n, d) / 64` and it costs less than half
    /// (then with `oversample = n_components` and 7 power iterations).
    Auto,
    /// Eigen-decompose the `d x d` covariance matrix.
    Covariance,
    /// Eigen-decompose the `n x n` Gram matrix and map back.
    Gram,
    /// Randomised subspace iteration with `n_components + oversample` probe
    /// vectors and `power_iters` passes of `Xc Xc^T`.
    Randomized { oversample: usize, power_iters: usize },
}

/// Parameters of [`Pca::fit_with`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PcaConfig {
    /// Output dimension (`1 ..= min(n, d)`).
    pub n_components: usize,
    /// Divide each projected coordinate by `sqrt(eigenvalue + eps)`.
    pub whiten: bool,
    /// Whitening regularisation (see [`WhitenEps::default`]).
    pub whiten_eps: WhitenEps,
    /// Whitening strength `p`: coordinates are scaled by `(eigenvalue + eps)^(-p/2)`, so 1 is
    /// full whitening and 0.5 "square-root" (partial) whitening, which keeps the benefit of
    /// equalising the spectrum while amplifying the weakest directions far less: those are
    /// estimated worst when the training set is small next to the output dimension.
    pub whiten_power: f32,
    /// Decomposition route.
    pub solver: PcaSolver,
    /// Seed of the randomised solver's Gaussian test matrix (unused by the
    /// exact routes).
    pub seed: u64,
}

impl PcaConfig {
    /// Configuration with the default eps and solver.
    pub fn new(n_components: usize, whiten: bool, seed: u64) -> Self {
        Self {
            n_components,
            whiten,
            whiten_eps: WhitenEps::default(),
            whiten_power: 1.0,
            solver: PcaSolver::Auto,
            seed,
        }
    }
}

/// A fitted PCA projection `y = diag(g) · U · (x - mean)`, with `g = 1` or
/// the whitening gains `(eigenvalue + whiten_eps)^(-whiten_power / 2)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pca {
    /// Training mean (length `d_in`).
    pub mean: Array1<f32>,
    /// Principal directions as rows (`d_out x d_in`), orthonormal, ordered by
    /// decreasing eigenvalue.
    pub components: Array2<f32>,
    /// Variance of the training data along each component (denominator
    /// `n - 1`).
    pub eigenvalues: Array1<f32>,
    /// Whether [`Pca::transform`] whitens.
    pub whiten: bool,
    /// The absolute eps actually added to the eigenvalues when whitening.
    pub whiten_eps: f32,
    /// Whitening strength (1: full; see [`PcaConfig::whiten_power`]).
    #[serde(default = "full_whitening")]
    pub whiten_power: f32,
    /// Share of the training data's variance the components carry (0 when not known, e.g. a
    /// model saved before it was recorded).
    #[serde(default)]
    pub explained_variance_ratio: f64,
}

fn check_shape(n: usize, d: usize, k: usize) -> Result<()> {
    if n == 0 || d == 0 {
        return Err(LinalgError::InvalidArgument(format!("PCA needs a non-empty matrix, got {n}x{d}")));
    }
    if k == 0 || k > n.min(d) {
        return Err(LinalgError::InvalidArgument(format!("n_components must be in 1..={} for {n} samples of dimension {d}, got {k}", n.min(d))));
    }
    Ok(())
}

/// The route [`PcaSolver::Auto`] takes for an `n x d` matrix reduced to `k` (for reports).
pub fn auto_route(n: usize, d: usize, k: usize) -> PcaSolver {
    match solve::auto_solver(n, d, k) {
        solve::Solver::Covariance => PcaSolver::Covariance,
        solve::Solver::Gram => PcaSolver::Gram,
        solve::Solver::Randomized { oversample, power_iters } => PcaSolver::Randomized { oversample, power_iters },
        solve::Solver::Auto => PcaSolver::Auto,
    }
}

fn solver_of(s: PcaSolver) -> solve::Solver {
    match s {
        PcaSolver::Auto => solve::Solver::Auto,
        PcaSolver::Covariance => solve::Solver::Covariance,
        PcaSolver::Gram => solve::Solver::Gram,
        PcaSolver::Randomized { oversample, power_iters } => solve::Solver::Randomized { oversample, power_iters },
    }
}

fn full_whitening() -> f32 {
    1.0
}

impl Pca {
    /// Fits `n_components` components on the rows of `x` (`n x d`) with the
    /// default eps and automatic solver choice.
    pub fn fit(x: ArrayView2<f32>, n_components: usize, whiten: bool, seed: u64) -> Result<Pca> {
        Self::fit_with(x, &PcaConfig::new(n_components, whiten, seed))
    }

    /// Fits with explicit configuration.
    pub fn fit_with(x: ArrayView2<f32>, cfg: &PcaConfig) -> Result<Pca> {
        let (n, d) = x.dim();
        check_shape(n, d, cfg.n_components)?;
        if x.iter().any(|v| !v.is_finite()) {
            return Err(LinalgError::NonFinite("PCA training data"));
        }
        let model = solve::fit(x, cfg.n_components, solver_of(cfg.solver), cfg.seed).map_err(LinalgError::InvalidArgument)?;
        Self::from_model(model, cfg)
    }

    /// Fits on an `n x d` matrix supplied a column block at a time, so that it never has to
    /// exist as f32 (SPVP's 215,040-D training vectors are kept as f16 by the caller):
    /// `columns(c0, c1, out)` fills `out` with columns `c0..c1` of every row, row-major
    /// `n x (c1 - c0)`. It is called twice per block (the Gram matrix, then the map back).
    /// Non-finite values are an error.
    pub fn fit_columns(n: usize, d: usize, cfg: &PcaConfig, columns: impl FnMut(usize, usize, &mut [f32])) -> Result<Pca> {
        check_shape(n, d, cfg.n_components)?;
        let model = solve::fit_gram_blocks(n, d, cfg.n_components, columns, cfg.seed).map_err(|e| {
            if e.contains("non-finite") {
                LinalgError::NonFinite("PCA training data")
            } else {
                LinalgError::InvalidArgument(e)
            }
        })?;
        Self::from_model(model, cfg)
    }

    fn from_model(model: solve::PcaModel, cfg: &PcaConfig) -> Result<Pca> {
        let largest = model.eigenvalues.first().copied().unwrap_or(0.0).max(0.0);
        let whiten_eps = match cfg.whiten_eps {
            WhitenEps::Absolute(e) => e,
            WhitenEps::RelativeToLargest(r) => r * largest,
        };
        if whiten_eps.is_nan() || whiten_eps < 0.0 || (cfg.whiten && whiten_eps == 0.0 && model.eigenvalues.iter().any(|&l| l <= 0.0)) {
            return Err(LinalgError::InvalidArgument(format!(
                "whitening eps must be positive when some eigenvalue is zero, got {whiten_eps}"
            )));
        }
        let explained_variance_ratio = model.explained_variance_ratio();
        Ok(Pca {
            mean: Array1::from(model.mean),
            components: model.components,
            eigenvalues: Array1::from_iter(model.eigenvalues.iter().map(|&l| l.max(0.0))),
            whiten: cfg.whiten,
            whiten_eps,
            whiten_power: cfg.whiten_power,
            explained_variance_ratio,
        })
    }

    /// Input dimension.
    pub fn dim_in(&self) -> usize {
        self.components.ncols()
    }

    /// Output dimension.
    pub fn dim_out(&self) -> usize {
        self.components.nrows()
    }

    /// Per-component output gains (1 without whitening).
    fn gains(&self) -> Vec<f32> {
        self.eigenvalues
            .iter()
            .map(|&l| if self.whiten { (l + self.whiten_eps).powf(-0.5 * self.whiten_power) } else { 1.0 })
            .collect()
    }

    /// Projects the rows of `x` (`n x d_in`) to `n x d_out`.
    pub fn transform(&self, x: ArrayView2<f32>) -> Result<Array2<f32>> {
        if x.ncols() != self.dim_in() {
            return Err(shape_err("Pca::transform", format!("{} columns", self.dim_in()), x.ncols()));
        }
        let mean = self.mean.as_slice().ok_or_else(|| shape_err("Pca::transform", "contiguous mean", "strided"))?;
        let mut y = solve::project(mean, &self.components, x);
        let g = self.gains();
        y.axis_iter_mut(Axis(0)).for_each(|mut r| {
            r.iter_mut().zip(&g).for_each(|(v, gi)| *v *= gi);
        });
        Ok(y)
    }

    /// Projects a single vector.
    pub fn transform_vec(&self, v: &[f32]) -> Result<Vec<f32>> {
        if v.len() != self.dim_in() {
            return Err(shape_err("Pca::transform_vec", format!("length {}", self.dim_in()), v.len()));
        }
        let g = self.gains();
        // Centre once, then one dot product per component over contiguous rows, in parallel:
        // for SPVP (215,040-D in) this projection is a large part of the cost of a query.
        let centred: Vec<f32> = v.iter().zip(self.mean.iter()).map(|(vi, mi)| vi - mi).collect();
        let comps = self.components.as_standard_layout();
        let d = centred.len();
        let flat = comps.as_slice().ok_or_else(|| shape_err("Pca::transform_vec", "contiguous components", "strided"))?;
        Ok(flat.par_chunks(d.max(1)).zip(g.par_iter()).map(|(row, gi)| dot_f32(row, &centred) * gi).collect())
    }
}

/// Dot product with eight independent accumulators, so the compiler can keep it in SIMD lanes.
fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

