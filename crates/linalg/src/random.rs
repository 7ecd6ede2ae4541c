//! Seeded randomness shared by the trainers: row subsets and Gaussian samples.

use ndarray::{Array2, ArrayView2};
use rand::seq::index;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A seeded uniform random subset of `n` rows of `data` without replacement
/// (all rows, in order, when `n >= data.nrows()`). The paper samples
/// 10 million descriptors from the database to train its codebook.
pub fn sample_rows(data: ArrayView2<f32>, n: usize, seed: u64) -> Array2<f32> {
    if n >= data.nrows() {
        return data.to_owned();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut picked = index::sample(&mut rng, data.nrows(), n).into_vec();
    picked.sort_unstable();
    select_rows(data, &picked)
}

pub(crate) fn select_rows(data: ArrayView2<f32>, rows: &[usize]) -> Array2<f32> {
    let mut out = Array2::<f32>::zeros((rows.len(), data.ncols()));
    for (mut dst, &r) in out.rows_mut().into_iter().zip(rows) {
        dst.assign(&data.row(r));
    }
    out
}

/// Standard normal sample via Box–Muller (rand 0.9 alone has no normal distribution, and pulling
/// in `rand_distr` for this is not worth it).
pub fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// A seeded `n x d` matrix of standard normal samples.
pub fn gaussian_matrix(n: usize, d: usize, seed: u64) -> Array2<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Array2::from_shape_simple_fn((n, d), || gaussian(&mut rng))
}
