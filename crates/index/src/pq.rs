//! Product quantisation: compress each vector to M bytes, and score queries against the codes.
//!
//! A d-dimensional vector is cut into M sub-vectors; each sub-vector is replaced by the index of
//! its nearest centroid among 256 learnt for that sub-space (one byte). A query is not
//! quantised: asymmetric distance computation (ADC) builds, per query, an M x 256 lookup table of
//! sub-scores, after which scoring a database code costs M table lookups instead of d
//! multiply-adds. OPQ ([`Opq`]) first rotates the space so that the sub-spaces carry balanced,
//! less correlated energy, which lowers quantisation error for the same code size.

use vpr_linalg::gemm::{dot, l2sq, matmul_abt, par_matmul_abt};
use vpr_linalg::procrustes::{at_b, polar_orthogonal};
use crate::topk::{Hit, TopK};
use crate::Metric;
use anyhow::{ensure, Result};
use rand::seq::index::sample;
use rand::SeedableRng;
use rayon::prelude::*;

/// Centroids per sub-quantiser (8-bit codes).
pub const KSUB: usize = 256;

/// M sub-quantisers of 256 centroids each.
#[derive(Clone, Debug, PartialEq)]
pub struct ProductQuantizer {
    pub d: usize,
    pub m: usize,
    pub dsub: usize,
    /// m x 256 x dsub, row-major.
    pub centroids: Vec<f32>,
}

impl ProductQuantizer {
    /// Trains the M codebooks (in parallel) on row-major `data` (n x d).
    pub fn train(data: &[f32], d: usize, m: usize, seed: u64, iters: usize) -> Result<Self> {
        ensure!(m > 0 && d.is_multiple_of(m), "PQ{m}: dimension {d} is not a multiple of {m}");
        let n = data.len() / d;
        ensure!(n >= KSUB, "PQ training needs at least {KSUB} vectors, got {n}");
        let dsub = d / m;
        let books: Vec<Result<Vec<f32>>> = (0..m)
            .into_par_iter()
            .map(|j| {
                let sub: Vec<f32> = data.chunks_exact(d).flat_map(|r| r[j * dsub..(j + 1) * dsub].iter().copied()).collect();
                crate::quantizer::kmeans(&sub, dsub, KSUB, iters, seed.wrapping_add(j as u64 * 7919), Some(256), false)
            })
            .collect();
        let mut centroids = Vec::with_capacity(m * KSUB * dsub);
        for b in books {
            centroids.extend(b?);
        }
        Ok(ProductQuantizer { d, m, dsub, centroids })
    }

    fn book(&self, j: usize) -> &[f32] {
        &self.centroids[j * KSUB * self.dsub..(j + 1) * KSUB * self.dsub]
    }

    /// Encodes row-major vectors to n x m bytes.
    pub fn encode(&self, x: &[f32]) -> Vec<u8> {
        let mut codes = vec![0u8; x.len() / self.d * self.m];
        codes.par_chunks_mut(self.m * 256).zip(x.par_chunks(self.d * 256)).for_each(|(c, xs)| self.encode_into(xs, c));
        codes
    }

    /// Encodes a chunk of vectors (single-threaded); nearest centroid by matrix product.
    fn encode_into(&self, xs: &[f32], codes: &mut [u8]) {
        let (d, m, dsub) = (self.d, self.m, self.dsub);
        let n = xs.len() / d;
        let mut sub = vec![0.0f32; n * dsub];
        let mut ip = vec![0.0f32; n * KSUB];
        for j in 0..m {
            for (r, s) in xs.chunks_exact(d).zip(sub.chunks_exact_mut(dsub)) {
                s.copy_from_slice(&r[j * dsub..(j + 1) * dsub]);
            }
            let book = self.book(j);
            let norms: Vec<f32> = book.chunks_exact(dsub).map(|c| dot(c, c)).collect();
            matmul_abt(&sub, book, n, KSUB, dsub, 2.0, &mut ip);
            for (i, row) in ip.chunks_exact(KSUB).enumerate() {
                // argmin ||x - c||^2 = argmax 2 x.c - ||c||^2
                let mut best = (f32::NEG_INFINITY, 0usize);
                for (c, (&s, &nc)) in row.iter().zip(&norms).enumerate() {
                    let v = s - nc;
                    if v > best.0 {
                        best = (v, c);
                    }
                }
                codes[i * m + j] = best.1 as u8;
            }
        }
    }

    /// Reconstructs vectors from codes.
    pub fn decode(&self, codes: &[u8]) -> Vec<f32> {
        let mut out = Vec::with_capacity(codes.len() / self.m * self.d);
        for c in codes.chunks_exact(self.m) {
            for (j, &b) in c.iter().enumerate() {
                out.extend_from_slice(&self.book(j)[b as usize * self.dsub..(b as usize + 1) * self.dsub]);
            }
        }
        out
    }

    /// The ADC lookup table for one query: m x 256 sub-scores, "higher is better" (inner
    /// products, or negated squared distances for L2), so a code's score is the sum of m entries.
    pub fn table(&self, q: &[f32], metric: Metric, table: &mut Vec<f32>) {
        table.clear();
        for j in 0..self.m {
            let qs = &q[j * self.dsub..(j + 1) * self.dsub];
            for c in self.book(j).chunks_exact(self.dsub) {
                table.push(match metric {
                    Metric::InnerProduct => dot(qs, c),
                    Metric::L2 => -l2sq(qs, c),
                });
            }
        }
    }
}

/// ADC score of one code: the sum of its m table entries.
///
/// The table is viewed as rows of exactly 256 entries, so indexing a row by a `u8` needs no
/// bounds check and the loop compiles to plain loads; four accumulators hide their latency.
#[inline]
pub fn adc(table: &[f32], code: &[u8]) -> f32 {
    let (rows, _) = table.as_chunks::<KSUB>();
    let mut acc = [0.0f32; 4];
    let mut r4 = rows.chunks_exact(4);
    let mut c4 = code.chunks_exact(4);
    for (r, c) in (&mut r4).zip(&mut c4) {
        acc[0] += r[0][c[0] as usize];
        acc[1] += r[1][c[1] as usize];
        acc[2] += r[2][c[2] as usize];
        acc[3] += r[3][c[3] as usize];
    }
    for (r, &c) in r4.remainder().iter().zip(c4.remainder()) {
        acc[0] += r[c as usize];
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3])
}

/// Scans codes `codes` (ids from `ids`, or `first + i`) and pushes `bias + adc` into `top`.
#[inline]
pub fn scan_codes(table: &[f32], codes: &[u8], m: usize, bias: f32, ids: Option<&[u32]>, first: u32, top: &mut TopK) {
    assert_eq!(table.len(), m * KSUB, "ADC table does not match the code length");
    for (i, c) in codes.chunks_exact(m).enumerate() {
        let s = bias + adc(table, c);
        if s >= top.threshold() {
            top.push(s, ids.map_or(first + i as u32, |ids| ids[i]));
        }
    }
}

/// An OPQ rotation: `x_rot = x * rot^T`, with `rot` orthogonal (d x d).
#[derive(Clone, Debug, PartialEq)]
pub struct Opq {
    pub d: usize,
    pub rot: Vec<f32>,
}

impl Opq {
    /// Learns the rotation by alternating: rotate, train a quick PQ, solve Procrustes for the
    /// rotation mapping the data onto its reconstructions.
    pub fn train(data: &[f32], d: usize, m: usize, seed: u64, outer_iters: usize) -> Result<Self> {
        let n = data.len() / d;
        ensure!(n >= KSUB, "OPQ training needs at least {KSUB} vectors, got {n}");
        let cap = 65536.min(n);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let x: Vec<f32> = if cap < n {
            let mut idx = sample(&mut rng, n, cap).into_vec();
            idx.sort_unstable();
            idx.iter().flat_map(|&i| data[i * d..(i + 1) * d].iter().copied()).collect()
        } else {
            data.to_vec()
        };
        let mut opq = Opq { d, rot: (0..d * d).map(|i| if i % (d + 1) == 0 { 1.0 } else { 0.0 }).collect() };
        for it in 0..outer_iters {
            let xr = opq.apply(&x);
            let pq = ProductQuantizer::train(&xr, d, m, seed.wrapping_add(it as u64), 4)?;
            let y = pq.decode(&pq.encode(&xr));
            // min ||x R - y|| over orthogonal R: R = polar(x^T y); rot = R^T = polar(y^T x).
            let ytx = at_b(&y, &x, cap, d, d);
            opq.rot = polar_orthogonal(&ytx, d);
        }
        Ok(opq)
    }

    /// Rotates row-major vectors.
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        let n = x.len() / self.d;
        let mut out = vec![0.0; x.len()];
        par_matmul_abt(x, &self.rot, n, self.d, self.d, &mut out);
        out
    }
}

/// Exhaustive search over PQ codes (factory `PQm`).
#[derive(Clone, Debug)]
pub struct PqIndex {
    pub metric: Metric,
    pub pq: ProductQuantizer,
    pub codes: Vec<u8>,
}

impl PqIndex {
    pub fn len(&self) -> usize {
        self.codes.len() / self.pq.m
    }

    pub fn is_empty(&self) -> bool {
        self.codes.is_empty()
    }

    /// The `k` best hits per query by ADC score.
    pub fn search(&self, queries: &[f32], k: usize) -> Vec<Vec<Hit>> {
        let (d, m) = (self.pq.d, self.pq.m);
        let nq = queries.len() / d;
        let one = |q: &[f32]| {
            let mut table = Vec::new();
            self.pq.table(q, self.metric, &mut table);
            if nq >= rayon::current_num_threads() {
                let mut top = TopK::new(k);
                scan_codes(&table, &self.codes, m, 0.0, None, 0, &mut top);
                top.into_sorted()
            } else {
                const CH: usize = 16384;
                self.codes
                    .par_chunks(CH * m)
                    .enumerate()
                    .fold(
                        || TopK::new(k),
                        |mut top, (ci, c)| {
                            scan_codes(&table, c, m, 0.0, None, (ci * CH) as u32, &mut top);
                            top
                        },
                    )
                    .reduce(|| TopK::new(k), |mut a, b| {
                        a.merge(&b);
                        a
                    })
                    .into_sorted()
            }
        };
        queries.par_chunks(d).map(one).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    fn data(n: usize, d: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    fn mse(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>() / a.len() as f32
    }

    #[test]
    fn codes_reconstruct_and_adc_matches_decoded_scores() {
        let (n, d, m) = (2000, 16, 4);
        let x = data(n, d, 1);
        let pq = ProductQuantizer::train(&x, d, m, 5, 10).unwrap();
        let codes = pq.encode(&x);
        assert_eq!(codes.len(), n * m);
        let rec = pq.decode(&codes);
        // 256 centroids in 4 dims quantise uniform data far better than its variance (1/3).
        assert!(mse(&x, &rec) < 0.05, "mse {}", mse(&x, &rec));
        let q = data(1, d, 2);
        for metric in [Metric::InnerProduct, Metric::L2] {
            let mut t = Vec::new();
            pq.table(&q, metric, &mut t);
            for i in 0..20 {
                let r = &rec[i * d..(i + 1) * d];
                let want = match metric {
                    Metric::InnerProduct => dot(&q, r),
                    Metric::L2 => -l2sq(&q, r),
                };
                assert!((adc(&t, &codes[i * m..(i + 1) * m]) - want).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn opq_is_orthogonal_and_does_not_hurt() {
        // Correlated data: a random linear map of uniform noise, where rotation helps PQ.
        let (n, d, m) = (3000, 16, 4);
        let z = data(n, d, 3);
        let mix = data(d, d, 4);
        let mut x = vec![0.0; n * d];
        matmul_abt(&z, &mix, n, d, d, 1.0, &mut x);
        let opq = Opq::train(&x, d, m, 7, 4).unwrap();
        let rt = at_b(&opq.rot, &opq.rot, d, d, d);
        for i in 0..d {
            assert!((rt[i * d + i] - 1.0).abs() < 1e-3);
        }
        let plain = ProductQuantizer::train(&x, d, m, 1, 10).unwrap();
        let err_plain = mse(&x, &plain.decode(&plain.encode(&x)));
        let xr = opq.apply(&x);
        let rot = ProductQuantizer::train(&xr, d, m, 1, 10).unwrap();
        let err_rot = mse(&xr, &rot.decode(&rot.encode(&xr)));
        assert!(err_rot <= err_plain * 1.02, "OPQ {err_rot} vs PQ {err_plain}");
    }
}
