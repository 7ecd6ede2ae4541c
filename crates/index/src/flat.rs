//! Exact (brute-force) search: every database vector is scored against every query.
//!
//! Exact search is the reference every approximate index is measured against, and at the scale
//! of one city (10^5 to 10^6 descriptors) it is often fast enough on its own. Inner-product
//! search (every vpr descriptor is L2-normalised, so this is the common case) runs
//! [`vpr_linalg::knn`]: a register-tiled kernel that keeps the top-k in the kernel, so no score
//! matrix is ever written (batches run at ~93% of the FMA peak; single queries stream the
//! database at memory bandwidth). L2 search uses a blocked `gemm` product per database block with
//! the squared norms folded in.
//!
//! Vectors can be held as f32 or as f16 (half the memory and half the bytes a single query has to
//! read; widened in registers, so scores are exact for the stored f16 values). Vectors added in
//! memory live in one growing huge-page buffer per kind ([`HugeBuf`]): streaming a database
//! through 4 KiB pages halves the bandwidth a core gets.

use crate::topk::{Hit, TopK};
pub use vpr_linalg::gemm::{dot, l2sq, matmul_abt, par_matmul_abt};
use crate::Metric;
use half::f16;
use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};
use std::sync::Arc;
use crate::segfile::SegFile;
use rayon::prelude::*;
use std::cell::RefCell;
use vpr_linalg::knn::{self, HugeBuf};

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

/// Rows of stored vectors that are contiguous in memory.
#[derive(Clone)]
pub enum Chunk {
    F32(HugeBuf<f32>),
    F16(HugeBuf<f16>),
    /// A committed segment file of the index directory, served straight from its memory map
    /// (f16 bits or f32): opening an index copies nothing.
    Mapped { file: Arc<SegFile>, f16: bool },
}

/// A borrowed view of one chunk.
#[derive(Clone, Copy)]
pub enum Rows<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
}

impl Rows<'_> {
    fn len(&self) -> usize {
        match self {
            Rows::F32(v) => v.len(),
            Rows::F16(v) => v.len(),
        }
    }
}

impl Chunk {
    fn rows(&self) -> Rows<'_> {
        match self {
            Chunk::F32(v) => Rows::F32(v),
            Chunk::F16(v) => Rows::F16(v),
            // Both checked when the file was opened (kind, length, alignment).
            Chunk::Mapped { file, f16: true } => Rows::F16(file.u16s().map(|b| b.reinterpret_cast::<f16>()).unwrap_or(&[])),
            Chunk::Mapped { file, f16: false } => Rows::F32(file.f32s().unwrap_or(&[])),
        }
    }
}

impl std::fmt::Debug for Chunk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Chunk::F32(v) => write!(f, "F32({} values)", v.len()),
            Chunk::F16(v) => write!(f, "F16({} values)", v.len()),
            Chunk::Mapped { file, f16 } => write!(f, "Mapped({}, f16: {f16})", file.path.display()),
        }
    }
}

/// An exact index: stored vectors (in chunks) plus, for L2, their squared norms.
#[derive(Clone, Debug)]
pub struct FlatIndex {
    d: usize,
    metric: Metric,
    f16: bool,
    chunks: Vec<Chunk>,
    /// First row of each chunk, and the total at the end (`starts.len() == chunks.len() + 1`).
    starts: Vec<usize>,
    /// Squared norms of the stored vectors (L2 only): ||q - x||^2 = ||q||^2 + ||x||^2 - 2 q.x.
    norms: Vec<f32>,
}

impl FlatIndex {
    pub fn new(d: usize, metric: Metric, f16_storage: bool) -> Self {
        FlatIndex { d, metric, f16: f16_storage, chunks: Vec::new(), starts: vec![0], norms: Vec::new() }
    }

    /// Builds an f32 index over `vectors` (row-major, n x d).
    pub fn from_vectors(d: usize, metric: Metric, vectors: &[f32]) -> Self {
        let mut f = FlatIndex::new(d, metric, false);
        f.add(vectors);
        f
    }

    /// An index over committed segment files, served from their memory maps (no copy). Every
    /// file must hold f16 vectors when `f16`, f32 otherwise, of dimension `d`.
    pub fn mapped(d: usize, metric: Metric, f16: bool, files: Vec<Arc<SegFile>>) -> Self {
        let mut f = FlatIndex::new(d, metric, f16);
        for file in files {
            f.push_chunk(Chunk::Mapped { file, f16 });
        }
        f
    }

    fn push_chunk(&mut self, c: Chunk) {
        let rows = c.rows().len() / self.d.max(1);
        let first = *self.starts.last().expect("starts is never empty");
        self.chunks.push(c);
        self.starts.push(first + rows);
        if self.metric == Metric::L2 {
            for i in first..first + rows {
                let row = self.row_f32(i);
                self.norms.push(dot(&row, &row));
            }
        }
    }

    pub fn dim(&self) -> usize {
        self.d
    }

    pub fn metric(&self) -> Metric {
        self.metric
    }

    pub fn len(&self) -> usize {
        *self.starts.last().expect("starts is never empty")
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn is_f16(&self) -> bool {
        self.f16
    }

    /// Every stored value in row order, as f32 (for serialisation).
    pub fn values_f32(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len() * self.d);
        for c in &self.chunks {
            match c.rows() {
                Rows::F32(v) => out.extend_from_slice(v),
                Rows::F16(v) => out.extend(v.iter().map(|x| x.to_f32())),
            }
        }
        out
    }

    /// Every stored value in row order, as f16 bits (for serialisation of FlatF16).
    pub fn values_f16_bits(&self) -> Vec<u16> {
        let mut out = Vec::with_capacity(self.len() * self.d);
        for c in &self.chunks {
            match c.rows() {
                Rows::F32(v) => out.extend(v.iter().map(|&x| f16::from_f32(x).to_bits())),
                Rows::F16(v) => out.extend(v.iter().map(|x| x.to_bits())),
            }
        }
        out
    }

    /// Bytes of vector storage per database item.
    pub fn bytes_per_vector(&self) -> usize {
        self.d * if self.is_f16() { 2 } else { 4 } + if self.metric == Metric::L2 { 4 } else { 0 }
    }

    /// Appends row-major vectors (a multiple of `d` values). Consecutive additions grow one
    /// in-memory chunk, so an index built batch by batch is searched as one contiguous buffer.
    pub fn add(&mut self, vectors: &[f32]) {
        assert_eq!(vectors.len() % self.d.max(1), 0, "vector data is not a multiple of the dimension");
        if vectors.is_empty() {
            return;
        }
        let rows = vectors.len() / self.d.max(1);
        let first = self.len();
        let grown = match self.chunks.last_mut() {
            Some(Chunk::F16(buf)) if self.f16 => {
                buf.extend_from_slice(&vectors.iter().map(|&x| f16::from_f32(x)).collect::<Vec<_>>());
                true
            }
            Some(Chunk::F32(buf)) if !self.f16 => {
                buf.extend_from_slice(vectors);
                true
            }
            _ => false,
        };
        if !grown {
            let c = if self.f16 { Chunk::F16(HugeBuf::from_slice(&vectors.iter().map(|&x| f16::from_f32(x)).collect::<Vec<_>>())) } else { Chunk::F32(HugeBuf::from_slice(vectors)) };
            self.push_chunk(c);
            return;
        }
        *self.starts.last_mut().expect("starts is never empty") += rows;
        if self.metric == Metric::L2 {
            for i in first..first + rows {
                let row = self.row_f32(i);
                self.norms.push(dot(&row, &row));
            }
        }
    }

    /// Rebuilds an index from stored values (used when loading from disk).
    pub fn from_values(d: usize, metric: Metric, chunk: Chunk) -> Self {
        let f16 = matches!(chunk.rows(), Rows::F16(_));
        let mut f = FlatIndex::new(d, metric, f16);
        f.push_chunk(chunk);
        f
    }

    /// One stored vector, widened to f32.
    pub fn row_f32(&self, i: usize) -> Vec<f32> {
        let c = self.starts.partition_point(|&s| s <= i) - 1;
        let r = (i - self.starts[c]) * self.d..(i - self.starts[c] + 1) * self.d;
        match self.chunks[c].rows() {
            Rows::F32(v) => v[r].to_vec(),
            Rows::F16(v) => v[r].iter().map(|x| x.to_f32()).collect(),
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
        if nq == 0 {
            return Vec::new();
        }
        if self.metric == Metric::InnerProduct {
            return self.search_ip(queries, nq, k);
        }
        let br = self.block_rows();
        // Blocks never cross a chunk: each is one contiguous slice.
        let blocks: Vec<(usize, usize)> = (0..self.chunks.len())
            .flat_map(|c| {
                let (s0, s1) = (self.starts[c], self.starts[c + 1]);
                (s0..s1).step_by(br).map(move |s| (s, (s + br).min(s1)))
            })
            .collect();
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

    /// Inner-product search by the fused kernel, one call per chunk; chunks' lists are merged.
    fn search_ip(&self, queries: &[f32], nq: usize, k: usize) -> Vec<Vec<Hit>> {
        let d = self.d;
        let mut tops = vec![TopK::new(k); nq];
        for (c, chunk) in self.chunks.iter().enumerate() {
            let n = self.starts[c + 1] - self.starts[c];
            let (scores, ids) = match chunk.rows() {
                Rows::F32(v) => knn::search_ip(queries, nq, v, n, d, k),
                Rows::F16(v) => knn::search_ip_f16(queries, nq, v, n, d, k),
            };
            let first = self.starts[c] as u32;
            for (q, top) in tops.iter_mut().enumerate() {
                for (&s, &id) in scores[q * k..(q + 1) * k].iter().zip(&ids[q * k..(q + 1) * k]) {
                    if id >= 0 {
                        top.push(s, first + id as u32);
                    }
                }
            }
        }
        tops.into_iter().map(TopK::into_sorted).collect()
    }

    /// Scores `queries` against database rows `start..end` and pushes them into `tops`.
    fn scan_block(&self, queries: &[f32], (start, end): (usize, usize), tops: &mut [TopK]) {
        let d = self.d;
        let rows = end - start;
        WIDENED.with(|wide| {
            let mut wide = wide.borrow_mut();
            let c = self.starts.partition_point(|&s| s <= start) - 1;
            let (a, b) = ((start - self.starts[c]) * d, (end - self.starts[c]) * d);
            let block: &[f32] = match self.chunks[c].rows() {
                Rows::F32(v) => &v[a..b],
                Rows::F16(v) => {
                    wide.resize(rows * d, 0.0);
                    v[a..b].convert_to_f32_slice(&mut wide[..rows * d]);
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
