//! Exact (brute-force) search: every database vector is scored against every query.
//!
//! Exact search is the reference every approximate index is measured against, and at the scale
//! of one city (10^5 to 10^6 descriptors) it is often fast enough on its own. Scores come from a
//! blocked matrix product (queries x database block) computed by `gemm`, so the work runs at
//! matrix-multiply speed rather than one dot product at a time. The database is cut into blocks
//! whose score tile fits in cache-friendly scratch memory that each thread reuses across calls
//! (never an N x Q matrix). Large query batches are split across threads by query; small batches
//! (a single query) are split by database block and the per-block top-k lists are merged.
//!
//! Vectors can be held as f32 or as f16 (half the memory; each block is widened to f32 into
//! scratch before the product, so scores are exact for the stored f16 values).

use crate::topk::{Hit, TopK};
use crate::Metric;
use half::f16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use std::cell::RefCell;

/// Queries per matrix product: large enough for gemm efficiency, small enough that the
/// queries x block score tile stays a few MiB.
const QUERY_CHUNK: usize = 128;
/// Target size of one score tile / widened f16 block, in f32 elements.
const TILE_ELEMS: usize = 1 << 21;

thread_local! {
    /// Per-thread score tile, reused across blocks and calls.
    static SCORES: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// Per-thread f32 copy of an f16 block.
    static WIDENED: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// How database vectors are held in memory.
#[derive(Clone, Debug)]
pub enum Storage {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

impl Storage {
    fn len(&self) -> usize {
        match self {
            Storage::F32(v) => v.len(),
            Storage::F16(v) => v.len(),
        }
    }
}

/// An exact index: stored vectors plus, for L2, their squared norms.
#[derive(Clone, Debug)]
pub struct FlatIndex {
    d: usize,
    metric: Metric,
    storage: Storage,
    /// Squared norms of the stored vectors (L2 only): ||q - x||^2 = ||q||^2 + ||x||^2 - 2 q.x.
    norms: Vec<f32>,
}

impl FlatIndex {
    pub fn new(d: usize, metric: Metric, f16_storage: bool) -> Self {
        let storage = if f16_storage { Storage::F16(Vec::new()) } else { Storage::F32(Vec::new()) };
        FlatIndex { d, metric, storage, norms: Vec::new() }
    }

    /// Builds an f32 index over `vectors` (row-major, n x d).
    pub fn from_vectors(d: usize, metric: Metric, vectors: &[f32]) -> Self {
        let mut f = FlatIndex::new(d, metric, false);
        f.add(vectors);
        f
    }

    pub fn dim(&self) -> usize {
        self.d
    }

    pub fn metric(&self) -> Metric {
        self.metric
    }

    pub fn len(&self) -> usize {
        self.storage.len().checked_div(self.d).unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn storage(&self) -> &Storage {
        &self.storage
    }

    pub fn is_f16(&self) -> bool {
        matches!(self.storage, Storage::F16(_))
    }

    /// Bytes of vector storage per database item.
    pub fn bytes_per_vector(&self) -> usize {
        self.d * if self.is_f16() { 2 } else { 4 } + if self.metric == Metric::L2 { 4 } else { 0 }
    }

    /// Appends row-major vectors (a multiple of `d` values).
    pub fn add(&mut self, vectors: &[f32]) {
        assert_eq!(vectors.len() % self.d.max(1), 0, "vector data is not a multiple of the dimension");
        let start = self.storage.len();
        match &mut self.storage {
            Storage::F32(v) => v.extend_from_slice(vectors),
            Storage::F16(v) => v.extend(vectors.iter().map(|&x| f16::from_f32(x))),
        }
        if self.metric == Metric::L2 {
            for i in (start / self.d)..self.len() {
                let row = self.row_f32(i);
                self.norms.push(dot(&row, &row));
            }
        }
    }

    /// Rebuilds an index from stored parts (used when loading from disk).
    pub fn from_storage(d: usize, metric: Metric, storage: Storage) -> Self {
        let mut f = FlatIndex { d, metric, storage, norms: Vec::new() };
        if metric == Metric::L2 {
            f.norms = (0..f.len()).map(|i| {
                let r = f.row_f32(i);
                dot(&r, &r)
            }).collect();
        }
        f
    }

    /// One stored vector, widened to f32.
    pub fn row_f32(&self, i: usize) -> Vec<f32> {
        let r = i * self.d..(i + 1) * self.d;
        match &self.storage {
            Storage::F32(v) => v[r].to_vec(),
            Storage::F16(v) => v[r].iter().map(|x| x.to_f32()).collect(),
        }
    }

    /// Rows per database block, so that a widened block and a score tile stay near TILE_ELEMS.
    fn block_rows(&self) -> usize {
        (TILE_ELEMS / self.d.max(1)).clamp(256, 16384).min(TILE_ELEMS / QUERY_CHUNK)
    }

    /// The k best hits per query (internal scores: inner product, or negated squared distance).
    ///
    /// `queries` is row-major nq x d. Results are best first; fewer than k when the index is small.
    pub fn search(&self, queries: &[f32], k: usize) -> Vec<Vec<Hit>> {
        let d = self.d;
        assert_eq!(queries.len() % d.max(1), 0, "query data is not a multiple of the dimension");
        let nq = queries.len().checked_div(d).unwrap_or(0);
        let n = self.len();
        if nq == 0 {
            return Vec::new();
        }
        let br = self.block_rows();
        let blocks: Vec<(usize, usize)> = (0..n).step_by(br).map(|s| (s, (s + br).min(n))).collect();
        let threads = rayon::current_num_threads();
        let mut out: Vec<Vec<Hit>> = if nq >= threads * 32 {
            // Many queries: each thread takes query chunks and streams the whole database.
            let qc = QUERY_CHUNK.min(nq.div_ceil(threads)).max(1);
            queries
                .par_chunks(qc * d)
                .flat_map_iter(|qs| {
                    let mut tops = vec![TopK::new(k); qs.len() / d];
                    for &b in &blocks {
                        self.scan_block(qs, b, &mut tops);
                    }
                    tops.into_iter().map(TopK::into_sorted)
                })
                .collect()
        } else {
            // Few queries: split the database across threads and merge the per-thread lists.
            blocks
                .par_iter()
                .fold(
                    || vec![TopK::new(k); nq],
                    |mut tops, &b| {
                        self.scan_block(queries, b, &mut tops);
                        tops
                    },
                )
                .reduce(
                    || vec![TopK::new(k); nq],
                    |mut a, b| {
                        for (x, y) in a.iter_mut().zip(&b) {
                            x.merge(y);
                        }
                        a
                    },
                )
                .into_iter()
                .map(TopK::into_sorted)
                .collect()
        };
        if self.metric == Metric::L2 {
            for (hits, q) in out.iter_mut().zip(queries.chunks_exact(d)) {
                let qn = dot(q, q);
                for h in hits.iter_mut() {
                    // Internal score is 2 q.x - ||x||^2; the distance cannot be negative.
                    h.score = (h.score - qn).min(0.0);
                }
            }
        }
        out
    }

    /// Scores `queries` against database rows `start..end` and pushes them into `tops`.
    fn scan_block(&self, queries: &[f32], (start, end): (usize, usize), tops: &mut [TopK]) {
        let d = self.d;
        let rows = end - start;
        WIDENED.with(|wide| {
            let mut wide = wide.borrow_mut();
            let block: &[f32] = match &self.storage {
                Storage::F32(v) => &v[start * d..end * d],
                Storage::F16(v) => {
                    wide.resize(rows * d, 0.0);
                    v[start * d..end * d].convert_to_f32_slice(&mut wide[..rows * d]);
                    &wide[..rows * d]
                }
            };
            SCORES.with(|scores| {
                let mut scores = scores.borrow_mut();
                for (qi, qs) in queries.chunks(QUERY_CHUNK * d).enumerate() {
                    let m = qs.len() / d;
                    scores.resize(m * rows, 0.0);
                    let tile = &mut scores[..m * rows];
                    // L2 ranks by 2 q.x - ||x||^2, so the product is scaled by 2.
                    let beta = if self.metric == Metric::L2 { 2.0 } else { 1.0 };
                    matmul_abt(qs, block, m, rows, d, beta, tile);
                    for (j, row) in tile.chunks_exact_mut(rows).enumerate() {
                        if self.metric == Metric::L2 {
                            for (s, &nx) in row.iter_mut().zip(&self.norms[start..end]) {
                                *s -= nx;
                            }
                        }
                        tops[qi * QUERY_CHUNK + j].push_slice(row, start as u32);
                    }
                }
            });
        });
    }
}

/// `out (m x n) = beta * a (m x k) * b(n x k)^T`, all row-major, single-threaded (callers parallelise).
pub fn matmul_abt(a: &[f32], b: &[f32], m: usize, n: usize, k: usize, beta: f32, out: &mut [f32]) {
    assert!(a.len() >= m * k && b.len() >= n * k && out.len() >= m * n, "matmul operand sizes");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        out[..m * n].fill(0.0);
        return;
    }
    // SAFETY: the asserts above bound every index gemm touches: dst is m x n with row stride n,
    // lhs is m x k with row stride k, rhs is b viewed as k x n (column j = row j of b).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            out.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            1,
            k as isize,
            b.as_ptr(),
            k as isize,
            1,
            0.0,
            beta,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `out = a * b^T` multi-threaded over row chunks of `a` (for large one-off products).
pub fn par_matmul_abt(a: &[f32], b: &[f32], m: usize, n: usize, k: usize, out: &mut [f32]) {
    let rows = 64usize;
    out[..m * n].par_chunks_mut(rows * n).zip(a[..m * k].par_chunks(rows * k)).for_each(|(o, a)| {
        matmul_abt(a, b, a.len() / k.max(1), n, k, 1.0, o);
    });
}

/// Dot product with several accumulators so the compiler can vectorise it.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// Re-scores a shortlist exactly from full vectors (`vecs`, row-major by id); the best `k`.
pub fn rerank_exact(q: &[f32], shortlist: &[Hit], vecs: &[f32], d: usize, metric: Metric, k: usize) -> Vec<Hit> {
    let mut exact = TopK::new(k);
    for h in shortlist {
        let x = &vecs[h.id as usize * d..(h.id as usize + 1) * d];
        let s = match metric {
            Metric::InnerProduct => dot(q, x),
            Metric::L2 => -l2sq(q, x),
        };
        exact.push(s, h.id);
    }
    exact.into_sorted()
}

/// Squared Euclidean distance.
#[inline]
pub fn l2sq(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| (x - y) * (x - y)).sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            let t = x[i] - y[i];
            acc[i] += t * t;
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random(n: usize, d: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    /// Brute force in f64 with the same tie rule, as the reference.
    fn brute(db: &[f32], q: &[f32], d: usize, k: usize, metric: Metric) -> Vec<u32> {
        let mut s: Vec<(f64, u32)> = db
            .chunks_exact(d)
            .enumerate()
            .map(|(i, x)| {
                let v = match metric {
                    Metric::InnerProduct => x.iter().zip(q).map(|(a, b)| (*a as f64) * (*b as f64)).sum::<f64>(),
                    Metric::L2 => -x.iter().zip(q).map(|(a, b)| ((*a - *b) as f64).powi(2)).sum::<f64>(),
                };
                (v, i as u32)
            })
            .collect();
        s.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        s.iter().take(k).map(|x| x.1).collect()
    }

    #[test]
    fn exact_equals_brute_force() {
        // Sizes straddle block and query-chunk boundaries; both parallel strategies are used.
        for &(n, d, nq) in &[(5000usize, 24usize, 3usize), (20000, 40, 300), (7, 8, 2), (1000, 17, 0)] {
            let db = random(n, d, 1);
            let q = random(nq, d, 2);
            for metric in [Metric::InnerProduct, Metric::L2] {
                let idx = FlatIndex::from_vectors(d, metric, &db);
                let res = idx.search(&q, 10);
                assert_eq!(res.len(), nq);
                for (i, hits) in res.iter().enumerate() {
                    let got: Vec<u32> = hits.iter().map(|h| h.id).collect();
                    let want = brute(&db, &q[i * d..(i + 1) * d], d, 10, metric);
                    assert_eq!(got, want, "n={n} d={d} query {i} {metric}");
                    if metric == Metric::L2 {
                        let exact = l2sq(&db[hits[0].id as usize * d..][..d], &q[i * d..][..d]);
                        assert!((-hits[0].score - exact).abs() < 1e-3 * (1.0 + exact));
                    }
                }
            }
        }
    }

    #[test]
    fn f16_storage_is_exact_over_f16_values() {
        let (n, d) = (3000, 32);
        let db: Vec<f32> = random(n, d, 3).iter().map(|&x| f16::from_f32(x).to_f32()).collect();
        let q = random(5, d, 4);
        let mut idx = FlatIndex::new(d, Metric::InnerProduct, true);
        idx.add(&db);
        assert_eq!(idx.bytes_per_vector(), 64);
        for (i, hits) in idx.search(&q, 5).iter().enumerate() {
            let got: Vec<u32> = hits.iter().map(|h| h.id).collect();
            assert_eq!(got, brute(&db, &q[i * d..(i + 1) * d], d, 5, Metric::InnerProduct));
        }
    }

    #[test]
    fn small_index_returns_fewer_hits() {
        let idx = FlatIndex::from_vectors(4, Metric::InnerProduct, &random(3, 4, 5));
        let res = idx.search(&random(1, 4, 6), 10);
        assert_eq!(res[0].len(), 3);
    }
}
