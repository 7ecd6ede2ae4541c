//! Seeded k-means: the training step behind coarse (IVF) and product quantisers.
//!
//! k-means++ seeding (on a bounded candidate pool, since exact k-means++ costs n*k*d) then Lloyd
//! iterations whose assignment step is an exact nearest-centroid search through [`FlatIndex`]
//! (a matrix product, so training runs at gemm speed) and whose update step sums in parallel.
//! Empty clusters are re-seeded by splitting the largest one, as FAISS does, so no centroid is
//! wasted. Everything is driven by one seed, so a rebuilt index is identical.

use crate::flat::{l2sq, FlatIndex};
use crate::Metric;
use anyhow::{ensure, Result};
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Parameters of one k-means run.
#[derive(Clone, Debug)]
pub struct KMeans {
    pub k: usize,
    pub iters: usize,
    pub seed: u64,
    /// Training points beyond `k * max_points_per_centroid` are subsampled away (FAISS uses 256).
    pub max_points_per_centroid: usize,
    /// Normalise centroids to unit length after each update (spherical k-means), as FAISS does
    /// for inner-product coarse quantisers: the inner-product assignment used at search time then
    /// agrees with the L2 assignment used in training, and residuals stay small.
    pub spherical: bool,
}

impl KMeans {
    pub fn new(k: usize, seed: u64) -> Self {
        KMeans { k, iters: 20, seed, max_points_per_centroid: 256, spherical: false }
    }

    /// Trains on row-major `data` (n x d) and returns k x d centroids.
    pub fn train(&self, data: &[f32], d: usize) -> Result<Vec<f32>> {
        ensure!(d > 0 && data.len().is_multiple_of(d), "k-means data is not a multiple of the dimension {d}");
        let n = data.len() / d;
        let k = self.k;
        ensure!(k > 0, "k-means needs k >= 1");
        ensure!(n >= k, "k-means needs at least k = {k} training points, got {n}");
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);

        let cap = k.saturating_mul(self.max_points_per_centroid.max(1));
        let owned;
        let (x, n) = if n > cap {
            let mut idx = sample(&mut rng, n, cap).into_vec();
            idx.sort_unstable();
            owned = idx.iter().flat_map(|&i| data[i * d..(i + 1) * d].iter().copied()).collect::<Vec<f32>>();
            (&owned[..], cap)
        } else {
            (data, n)
        };

        let mut cent = plus_plus(x, n, d, k, &mut rng);
        let mut assign = vec![0u32; n];
        for _ in 0..self.iters {
            let idx = FlatIndex::from_vectors(d, Metric::L2, &cent);
            let hits = idx.search(x, 1);
            let mut changed = 0usize;
            for (a, h) in assign.iter_mut().zip(&hits) {
                let c = h.first().map_or(0, |h| h.id);
                changed += (*a != c) as usize;
                *a = c;
            }
            let (sums, counts) = x
                .par_chunks(d * 4096)
                .zip(assign.par_chunks(4096))
                .fold(
                    || (vec![0f64; k * d], vec![0usize; k]),
                    |(mut s, mut c), (xs, asg)| {
                        for (row, &a) in xs.chunks_exact(d).zip(asg) {
                            let a = a as usize;
                            c[a] += 1;
                            for (acc, &v) in s[a * d..(a + 1) * d].iter_mut().zip(row) {
                                *acc += v as f64;
                            }
                        }
                        (s, c)
                    },
                )
                .reduce(
                    || (vec![0f64; k * d], vec![0usize; k]),
                    |(mut s, mut c), (s2, c2)| {
                        s.iter_mut().zip(&s2).for_each(|(a, b)| *a += b);
                        c.iter_mut().zip(&c2).for_each(|(a, b)| *a += b);
                        (s, c)
                    },
                );
            let mut counts = counts;
            for j in 0..k {
                if counts[j] > 0 {
                    let inv = 1.0 / counts[j] as f64;
                    for t in 0..d {
                        cent[j * d + t] = (sums[j * d + t] * inv) as f32;
                    }
                }
            }
            split_empty(&mut cent, &mut counts, d, &mut rng);
            if self.spherical {
                for c in cent.chunks_exact_mut(d) {
                    let norm = crate::flat::dot(c, c).sqrt();
                    if norm > 0.0 {
                        c.iter_mut().for_each(|v| *v /= norm);
                    }
                }
            }
            if changed == 0 {
                break;
            }
        }
        Ok(cent)
    }
}

/// k-means++ seeding over a candidate pool of at most max(2k, 2^25 / d) points.
fn plus_plus(x: &[f32], n: usize, d: usize, k: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let pool_n = n.min((2 * k).max((1usize << 25) / d));
    let pool: Vec<usize> = if pool_n < n { sample(rng, n, pool_n).into_vec() } else { (0..n).collect() };
    let row = |i: usize| &x[pool[i] * d..(pool[i] + 1) * d];
    let mut cent = Vec::with_capacity(k * d);
    let first = rng.random_range(0..pool_n);
    cent.extend_from_slice(row(first));
    let mut best: Vec<f32> = (0..pool_n).into_par_iter().map(|i| l2sq(row(i), row(first))).collect();
    for _ in 1..k {
        let total: f64 = best.iter().map(|&v| v as f64).sum();
        let pick = if total > 0.0 {
            let mut r = rng.random::<f64>() * total;
            let mut pick = pool_n - 1;
            for (i, &v) in best.iter().enumerate() {
                r -= v as f64;
                if r <= 0.0 && v > 0.0 {
                    pick = i;
                    break;
                }
            }
            pick
        } else {
            rng.random_range(0..pool_n)
        };
        let c = row(pick).to_vec();
        best.par_iter_mut().enumerate().for_each(|(i, b)| *b = b.min(l2sq(row(i), &c)));
        cent.extend_from_slice(&c);
    }
    cent
}

/// Re-seeds each empty cluster by splitting the currently largest one in two (symmetric nudge).
fn split_empty(cent: &mut [f32], counts: &mut [usize], d: usize, rng: &mut ChaCha8Rng) {
    const EPS: f32 = 1.0 / 1024.0;
    for j in 0..counts.len() {
        if counts[j] != 0 {
            continue;
        }
        let (big, &bc) = counts.iter().enumerate().max_by_key(|(_, c)| **c).unwrap_or((0, &0));
        if bc < 2 {
            continue;
        }
        for t in 0..d {
            let v = cent[big * d + t];
            let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
            cent[j * d + t] = v * (1.0 + sign * EPS) + sign * EPS * 1e-3;
            cent[big * d + t] = v * (1.0 - sign * EPS) - sign * EPS * 1e-3;
        }
        counts[j] = bc / 2;
        counts[big] = bc - bc / 2;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_separated_clusters_deterministically() {
        // Four tight blobs far apart: every centroid must land on a distinct blob.
        let d = 3;
        let centres = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 10.0]];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut data = Vec::new();
        for i in 0..400 {
            for &c in &centres[i % 4] {
                data.push(c + rng.random_range(-0.1f32..0.1));
            }
        }
        let km = KMeans::new(4, 9);
        let c = km.train(&data, d).unwrap();
        for ctr in &centres {
            let near = c.chunks_exact(d).map(|r| l2sq(r, ctr)).fold(f32::INFINITY, f32::min);
            assert!(near < 0.05, "no centroid near {ctr:?}: {c:?}");
        }
        assert_eq!(c, km.train(&data, d).unwrap(), "same seed, same centroids");
        assert!(KMeans::new(500, 1).train(&data, d).is_err(), "k > n is an error");
    }
}
