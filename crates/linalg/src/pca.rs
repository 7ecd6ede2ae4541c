//! Principal component analysis, optionally whitening.
//!
//! Used twice in the pipeline: DELF's 1024/2048-D activations are reduced to
//! 40-D before VLAD, and the paper reduces each 10 240-D patch VLAD to
//! 256–2048-D. The two cases have opposite shapes, so the fit picks its route
//! from the data:
//!
//! * `n > d` (many samples, few dimensions): eigen-decompose the `d x d`
//!   covariance matrix ([`PcaSolver::Covariance`]).
//! * `n <= d` (few samples, huge dimension): eigen-decompose the `n x n` Gram
//!   matrix `Xc Xc^T` and map its eigenvectors back with `u = Xc^T v / √λ`
//!   ([`PcaSolver::Gram`]); the non-zero spectrum is the same.
//! * both large: a seeded randomised subspace iteration (Halko, Martinsson &
//!   Tropp 2011) that only ever forms `n x l` and `d x l` matrices
//!   (`l` = components + oversampling) ([`PcaSolver::Randomized`]).
//!
//! Everything is deterministic: the only randomness is the seeded test matrix
//! of the randomised solver, reductions run in a fixed order, and each
//! component's sign is fixed so its largest-magnitude entry is positive.

use ndarray::{Array1, Array2, ArrayView2, Axis};
use rand::SeedableRng;
use rayon::prelude::*;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{shape_err, LinalgError, Result};
use crate::random::gaussian;
use crate::dense::{fix_sign, gram_tn_f64, orthonormalize_columns, par_matmul, par_matmul_tn, symmetric_eigen};

/// Largest `min(n, d)` for which [`PcaSolver::Auto`] uses an exact
/// eigen-decomposition. The solve is O(m³): measured on the 2-core build
/// machine (release) about 0.04 s at m = 256, 0.4 s at 512 and 4–5 s at
/// 1024; beyond that the randomised solver is far cheaper for the usual
/// small `n_components`.
pub const EXACT_LIMIT: usize = 1024;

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
    /// Exact covariance route if `n > d`, exact Gram route otherwise, as long
    /// as `min(n, d) <= EXACT_LIMIT`; beyond that the randomised solver with
    /// `oversample = max(10, n_components / 10)` and 4 power iterations,
    /// unless so many components are requested that it would not save work
    /// (`n_components + oversample >= min(n, d) / 2`). Its cost is about ten
    /// `n x d x l` products: ~20 s CPU for 5000 x 10 240 -> 256 on the build
    /// machine.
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
            solver: PcaSolver::Auto,
            seed,
        }
    }
}

/// A fitted PCA projection `y = diag(g) · U · (x - mean)`, with `g = 1` or
/// the whitening gains `1 / sqrt(eigenvalue + whiten_eps)`.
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
        let k = cfg.n_components;
        if n == 0 || d == 0 {
            return Err(LinalgError::InvalidArgument(format!("PCA needs a non-empty matrix, got {n}x{d}")));
        }
        if k == 0 || k > n.min(d) {
            return Err(LinalgError::InvalidArgument(format!(
                "n_components must be in 1..={} for {n} samples of dimension {d}, got {k}",
                n.min(d)
            )));
        }
        if x.iter().any(|v| !v.is_finite()) {
            return Err(LinalgError::NonFinite("PCA training data"));
        }
        let mean = column_mean(x);
        let mut xc = x.to_owned();
        for mut r in xc.rows_mut() {
            r.iter_mut().zip(mean.iter()).for_each(|(v, &m)| *v = (f64::from(*v) - m) as f32);
        }
        let denom = if n > 1 { (n - 1) as f64 } else { 1.0 };

        let solver = match cfg.solver {
            PcaSolver::Auto => {
                let m = n.min(d);
                let oversample = (k / 10).max(10);
                if m <= EXACT_LIMIT || k + oversample >= m / 2 {
                    if n > d {
                        PcaSolver::Covariance
                    } else {
                        PcaSolver::Gram
                    }
                } else {
                    PcaSolver::Randomized { oversample, power_iters: 4 }
                }
            }
            other => other,
        };
        let (components, eigen) = match solver {
            PcaSolver::Covariance => covariance_route(xc.view(), k, denom)?,
            PcaSolver::Gram => gram_route(xc.view(), k, denom)?,
            PcaSolver::Randomized { oversample, power_iters } => {
                randomized_route(xc.view(), k, oversample, power_iters, cfg.seed, denom)?
            }
            PcaSolver::Auto => unreachable!("Auto is resolved above"),
        };
        let largest = eigen.first().copied().unwrap_or(0.0).max(0.0);
        let whiten_eps = match cfg.whiten_eps {
            WhitenEps::Absolute(e) => e,
            WhitenEps::RelativeToLargest(r) => r * largest as f32,
        };
        if whiten_eps.is_nan() || whiten_eps < 0.0 || (cfg.whiten && whiten_eps == 0.0 && eigen.iter().any(|&l| l <= 0.0)) {
            return Err(LinalgError::InvalidArgument(format!(
                "whitening eps must be positive when some eigenvalue is zero, got {whiten_eps}"
            )));
        }
        Ok(Pca {
            mean: mean.mapv(|v| v as f32),
            components,
            eigenvalues: Array1::from_iter(eigen.iter().map(|&l| l.max(0.0) as f32)),
            whiten: cfg.whiten,
            whiten_eps,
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
            .map(|&l| if self.whiten { 1.0 / (l + self.whiten_eps).sqrt() } else { 1.0 })
            .collect()
    }

    /// Projects the rows of `x` (`n x d_in`) to `n x d_out`.
    pub fn transform(&self, x: ArrayView2<f32>) -> Result<Array2<f32>> {
        if x.ncols() != self.dim_in() {
            return Err(shape_err("Pca::transform", format!("{} columns", self.dim_in()), x.ncols()));
        }
        let mut xc = x.to_owned();
        let mean = self.mean.view();
        xc.axis_iter_mut(Axis(0)).for_each(|mut r| r -= &mean);
        let mut y = par_matmul(xc.view(), self.components.t())?;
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

fn column_mean(x: ArrayView2<f32>) -> Array1<f64> {
    let mut m = Array1::<f64>::zeros(x.ncols());
    for r in x.rows() {
        m.iter_mut().zip(r.iter()).for_each(|(a, &b)| *a += f64::from(b));
    }
    m / x.nrows() as f64
}

/// Components from the `d x d` covariance matrix.
fn covariance_route(xc: ArrayView2<f32>, k: usize, denom: f64) -> Result<(Array2<f32>, Vec<f64>)> {
    let cov = gram_tn_f64(xc) / denom;
    let eig = symmetric_eigen(cov.view())?;
    let mut comps = Array2::<f32>::zeros((k, xc.ncols()));
    for i in 0..k {
        comps.row_mut(i).assign(&eig.vectors.row(i).mapv(|v| v as f32));
    }
    Ok((comps, eig.values.iter().take(k).copied().collect()))
}

/// Components from the `n x n` Gram matrix `Xc Xc^T`, mapped back to input
/// space. Directions beyond the data's rank are completed orthonormally.
fn gram_route(xc: ArrayView2<f32>, k: usize, denom: f64) -> Result<(Array2<f32>, Vec<f64>)> {
    let gram = gram_tn_f64(xc.t());
    let eig = symmetric_eigen(gram.view())?;
    let top = eig.values.first().copied().unwrap_or(0.0);
    let kept = (0..k.min(eig.values.len())).take_while(|&i| top > 0.0 && eig.values[i] > top * 1e-10).count();
    // All kept components in one matrix product, U = Xc^T V Lambda^-1/2 (d x kept): with d in the
    // hundreds of thousands (SPVP) a mat-vec per component is n^2 d strided work, one GEMM is not.
    let n = xc.nrows();
    let v = Array2::from_shape_fn((n, kept), |(r, c)| (eig.vectors[[c, r]] / eig.values[c].sqrt()) as f32);
    let u = par_matmul_tn(xc, v.view())?;
    let mut rows: Vec<Vec<f64>> = Vec::with_capacity(k);
    let mut values = Vec::with_capacity(k);
    for i in 0..kept {
        let mut col: Vec<f64> = u.column(i).iter().map(|&x| f64::from(x)).collect();
        fix_sign(&mut col);
        rows.push(col);
        values.push(eig.values[i] / denom);
    }
    finish_components(rows, values, k, xc.ncols())
}

/// Randomised range finder + small exact solve (Halko et al. 2011, alg. 4.4
/// with re-orthonormalisation after every product).
fn randomized_route(
    xc: ArrayView2<f32>,
    k: usize,
    oversample: usize,
    power_iters: usize,
    seed: u64,
    denom: f64,
) -> Result<(Array2<f32>, Vec<f64>)> {
    let (n, d) = xc.dim();
    let l = (k + oversample).min(n.min(d));
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let omega = Array2::from_shape_simple_fn((d, l), || gaussian(&mut rng));
    let mut q = orthonormalize_columns(par_matmul(xc, omega.view())?.view())?;
    for _ in 0..power_iters {
        let z = orthonormalize_columns(par_matmul_tn(xc, q.view())?.view())?;
        q = orthonormalize_columns(par_matmul(xc, z.view())?.view())?;
    }
    // B = Q^T Xc, stored transposed (d x l).
    let bt = par_matmul_tn(xc, q.view())?;
    let small = gram_tn_f64(bt.view());
    let eig = symmetric_eigen(small.view())?;
    let top = eig.values.first().copied().unwrap_or(0.0);
    let bt64 = bt.mapv(f64::from);
    let mut rows = Vec::with_capacity(k);
    let mut values = Vec::with_capacity(k);
    for i in 0..k.min(eig.values.len()) {
        let s2 = eig.values[i];
        if !(top > 0.0 && s2 > top * 1e-10) {
            break;
        }
        let mut u = bt64.dot(&eig.vectors.row(i)) / s2.sqrt();
        let u_slice = u.as_slice_mut().ok_or(LinalgError::InvalidArgument("internal: non-contiguous vector".into()))?;
        fix_sign(u_slice);
        rows.push(u_slice.to_vec());
        values.push(s2 / denom);
    }
    finish_components(rows, values, k, d)
}

/// Pads `rows` to `k` orthonormal directions (eigenvalue 0) by Gram–Schmidt
/// on the standard basis, then packs them as f32.
fn finish_components(mut rows: Vec<Vec<f64>>, mut values: Vec<f64>, k: usize, d: usize) -> Result<(Array2<f32>, Vec<f64>)> {
    let mut basis = 0;
    while rows.len() < k && basis < d {
        let mut v = vec![0.0f64; d];
        v[basis] = 1.0;
        basis += 1;
        for _ in 0..2 {
            for r in &rows {
                let dot: f64 = r.iter().zip(&v).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(r).for_each(|(x, ri)| *x -= dot * ri);
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 0.5 {
            v.iter_mut().for_each(|x| *x /= norm);
            rows.push(v);
            values.push(0.0);
        }
    }
    if rows.len() < k {
        return Err(LinalgError::InvalidArgument(format!("could only build {} of {k} components", rows.len())));
    }
    let mut comps = Array2::<f32>::zeros((k, d));
    for (i, r) in rows.iter().enumerate() {
        comps.row_mut(i).iter_mut().zip(r).for_each(|(c, &v)| *c = v as f32);
    }
    Ok((comps, values))
}

