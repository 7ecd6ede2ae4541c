//! Inverted file (IVF): search only the database vectors near the query.
//!
//! k-means splits the database into `nlist` cells; each vector is stored in the list of its
//! nearest coarse centroid. A query ranks the centroids and scans only the `nprobe` best lists,
//! so it touches about nprobe/nlist of the database. Lists hold either full vectors
//! (`IVFn,Flat`) or PQ codes of the residual x - centroid (`IVFn,PQm`), which quantises far more
//! finely than coding x itself. With `+R`, a shortlist ranked by PQ is re-scored exactly from
//! stored full vectors, recovering most of the recall lost to compression.

use crate::flat::{rerank_exact, FlatIndex};
use vpr_linalg::gemm::{dot, l2sq};
use crate::pq::{scan_codes, ProductQuantizer};
use crate::topk::{Hit, TopK};
use crate::Metric;
use anyhow::Result;
use rayon::prelude::*;

/// What each inverted list stores.
#[derive(Clone, Debug)]
pub enum ListCodec {
    /// Full f32 vectors.
    Flat,
    /// PQ codes of residuals.
    Pq(ProductQuantizer),
}

/// One inverted list: the ids of its members and their vectors (f32) or codes (bytes).
#[derive(Clone, Debug, Default)]
pub struct InvList {
    pub ids: Vec<u32>,
    pub vectors: Vec<f32>,
    pub codes: Vec<u8>,
}

#[derive(Clone, Debug)]
pub struct IvfIndex {
    pub d: usize,
    pub metric: Metric,
    /// nlist x d coarse centroids.
    pub centroids: Vec<f32>,
    pub codec: ListCodec,
    pub lists: Vec<InvList>,
    /// Full vectors by id for exact re-ranking (`+R`), row-major.
    pub refine: Option<Vec<f32>>,
    pub ntotal: usize,
    quantizer: FlatIndex,
}

/// Training sample size per coarse centroid (FAISS warns below 39 and caps at 256).
pub const TRAIN_POINTS_PER_LIST: usize = 64;

impl IvfIndex {
    /// Trains the coarse quantiser (and the residual PQ if `pq_m` is given) on `train`.
    pub fn train(train: &[f32], d: usize, metric: Metric, nlist: usize, pq_m: Option<usize>, refine: bool, seed: u64) -> Result<Self> {
        let spherical = metric == Metric::InnerProduct;
        let centroids = crate::quantizer::kmeans(train, d, nlist, 10, seed, Some(TRAIN_POINTS_PER_LIST), spherical)?;
        let quantizer = FlatIndex::from_vectors(d, metric, &centroids);
        let codec = match pq_m {
            None => ListCodec::Flat,
            Some(m) => {
                let n = train.len() / d;
                let cap = n.min(256 * 256);
                let sample = &train[..cap * d];
                let assign = quantizer.search(sample, 1);
                let mut resid = sample.to_vec();
                for (r, h) in resid.chunks_exact_mut(d).zip(&assign) {
                    let c = h.first().map_or(0, |h| h.id as usize);
                    r.iter_mut().zip(&centroids[c * d..(c + 1) * d]).for_each(|(v, c)| *v -= c);
                }
                ListCodec::Pq(ProductQuantizer::train(&resid, d, m, seed ^ 0x9e37_79b9, 20)?)
            }
        };
        Ok(Self::from_parts(d, metric, centroids, codec, refine))
    }

    /// An empty index around trained parts (also used when loading from disk).
    pub fn from_parts(d: usize, metric: Metric, centroids: Vec<f32>, codec: ListCodec, refine: bool) -> Self {
        let nlist = centroids.len() / d;
        let quantizer = FlatIndex::from_vectors(d, metric, &centroids);
        IvfIndex { d, metric, centroids, codec, lists: vec![InvList::default(); nlist], refine: refine.then(Vec::new), ntotal: 0, quantizer }
    }

    pub fn nlist(&self) -> usize {
        self.lists.len()
    }

    /// Appends vectors; their ids continue from the current count.
    pub fn add(&mut self, x: &[f32]) {
        let d = self.d;
        const CH: usize = 16384;
        for chunk in x.chunks(CH * d) {
            let assign = self.quantizer.search(chunk, 1);
            let lists: Vec<usize> = assign.iter().map(|h| h.first().map_or(0, |h| h.id as usize)).collect();
            let codes = match &self.codec {
                ListCodec::Flat => Vec::new(),
                ListCodec::Pq(pq) => {
                    let mut resid = chunk.to_vec();
                    resid.par_chunks_mut(d).zip(&lists).for_each(|(r, &l)| {
                        r.iter_mut().zip(&self.centroids[l * d..(l + 1) * d]).for_each(|(v, c)| *v -= c)
                    });
                    pq.encode(&resid)
                }
            };
            for (i, (&l, row)) in lists.iter().zip(chunk.chunks_exact(d)).enumerate() {
                let list = &mut self.lists[l];
                list.ids.push((self.ntotal + i) as u32);
                match &self.codec {
                    ListCodec::Flat => list.vectors.extend_from_slice(row),
                    ListCodec::Pq(pq) => list.codes.extend_from_slice(&codes[i * pq.m..(i + 1) * pq.m]),
                }
            }
            if let Some(r) = &mut self.refine {
                r.extend_from_slice(chunk);
            }
            self.ntotal += chunk.len() / d;
        }
    }

    /// Bytes stored per database vector (codes + id, plus full vectors for `+R`).
    pub fn bytes_per_vector(&self) -> usize {
        let code = match &self.codec {
            ListCodec::Flat => 4 * self.d,
            ListCodec::Pq(pq) => pq.m,
        };
        code + 4 + if self.refine.is_some() { 4 * self.d } else { 0 }
    }

    /// The `k` best hits per query, scanning `nprobe` lists; `+R` re-ranks `rerank` candidates.
    pub fn search(&self, queries: &[f32], k: usize, nprobe: usize, rerank: usize) -> Vec<Vec<Hit>> {
        let d = self.d;
        let nq = queries.len() / d;
        let nprobe = nprobe.clamp(1, self.nlist().max(1));
        let probes = self.quantizer.search(queries, nprobe);
        let shortlist = if self.refine.is_some() { rerank.max(k) } else { k };
        let parallel_lists = nq < rayon::current_num_threads();
        let run = |(q, probe): (&[f32], &Vec<Hit>)| {
            let mut ip_table = Vec::new();
            if let (ListCodec::Pq(pq), Metric::InnerProduct) = (&self.codec, self.metric) {
                // For inner product the table does not depend on the list: q.(c + r) = q.c + q.r.
                pq.table(q, self.metric, &mut ip_table);
            }
            let top = if parallel_lists {
                probe
                    .par_iter()
                    .fold(
                        || (TopK::new(shortlist), Vec::new()),
                        |(mut top, mut scratch), p| {
                            self.scan_list(q, p, &ip_table, &mut scratch, &mut top);
                            (top, scratch)
                        },
                    )
                    .map(|(top, _)| top)
                    .reduce(|| TopK::new(shortlist), |mut a, b| {
                        a.merge(&b);
                        a
                    })
            } else {
                let mut top = TopK::new(shortlist);
                let mut scratch = Vec::new();
                for p in probe {
                    self.scan_list(q, p, &ip_table, &mut scratch, &mut top);
                }
                top
            };
            match &self.refine {
                Some(vecs) => rerank_exact(q, &top.into_sorted(), vecs, d, self.metric, k),
                None => top.into_sorted(),
            }
        };
        if parallel_lists {
            queries.chunks_exact(d).zip(&probes).map(run).collect()
        } else {
            queries.par_chunks_exact(d).zip(&probes).map(run).collect()
        }
    }

    /// Scores every member of list `probe.id` against `q` into `top`.
    ///
    /// `ip_table` is the query's inner-product ADC table (list independent); `scratch` holds the
    /// per-list table of the query residual for L2.
    fn scan_list(&self, q: &[f32], probe: &Hit, ip_table: &[f32], scratch: &mut Vec<f32>, top: &mut TopK) {
        let l = probe.id as usize;
        let list = &self.lists[l];
        match &self.codec {
            ListCodec::Flat => {
                for (row, &id) in list.vectors.chunks_exact(self.d).zip(&list.ids) {
                    let s = match self.metric {
                        Metric::InnerProduct => dot(q, row),
                        Metric::L2 => -l2sq(q, row),
                    };
                    top.push(s, id);
                }
            }
            ListCodec::Pq(pq) => {
                let (table, bias) = match self.metric {
                    // probe.score is q.c for the inner product.
                    Metric::InnerProduct => (ip_table, probe.score),
                    Metric::L2 => {
                        // ||q - c - r||^2: table over the query residual q - c.
                        let c = &self.centroids[l * self.d..(l + 1) * self.d];
                        let rq: Vec<f32> = q.iter().zip(c).map(|(a, b)| a - b).collect();
                        pq.table(&rq, Metric::L2, scratch);
                        (&scratch[..], 0.0)
                    }
                };
                scan_codes(table, &list.codes, pq.m, bias, Some(&list.ids), 0, top);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Clustered, L2-normalised data (like descriptors), so neighbours are well defined.
    fn clustered(n: usize, d: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let centres: Vec<f32> = (0..50 * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        (0..n)
            .flat_map(|i| {
                let c = (i * 31) % 50;
                let mut v: Vec<f32> = (0..d).map(|t| centres[c * d + t] + rng.random_range(-0.3f32..0.3)).collect();
                let norm = dot(&v, &v).sqrt();
                v.iter_mut().for_each(|x| *x /= norm);
                v
            })
            .collect()
    }

    fn recall_at_1(got: &[Vec<Hit>], want: &[Vec<Hit>]) -> f32 {
        got.iter().zip(want).filter(|(g, w)| g.first().map(|h| h.id) == w.first().map(|h| h.id)).count() as f32 / got.len() as f32
    }

    #[test]
    fn ivf_flat_with_all_lists_is_exact_and_pq_refine_is_close() {
        let (n, d) = (6000, 32);
        let x = clustered(n, d, 1);
        let q: Vec<f32> = x[..100 * d].iter().enumerate().map(|(i, v)| v + 0.002 * ((i % 7) as f32 - 3.0)).collect();
        for metric in [Metric::InnerProduct, Metric::L2] {
            let exact = FlatIndex::from_vectors(d, metric, &x).search(&q, 10);
            let mut flat = IvfIndex::train(&x, d, metric, 16, None, false, 3).unwrap();
            flat.add(&x);
            let all = flat.search(&q, 10, 16, 0);
            let ids = |r: &Vec<Vec<Hit>>| r.iter().map(|h| h.iter().map(|h| h.id).collect::<Vec<_>>()).collect::<Vec<_>>();
            assert_eq!(ids(&all), ids(&exact), "IVF,Flat probing every list must be exact ({metric})");

            let mut pq = IvfIndex::train(&x, d, metric, 16, Some(8), false, 3).unwrap();
            pq.add(&x);
            let r_pq = recall_at_1(&pq.search(&q, 10, 4, 0), &exact);
            let mut pqr = IvfIndex::train(&x, d, metric, 16, Some(8), true, 3).unwrap();
            pqr.add(&x);
            let r_pqr = recall_at_1(&pqr.search(&q, 10, 4, 100), &exact);
            // Queries are near-copies of database vectors. L2 tables score the residual q - c, so
            // the true neighbour's error is second order; inner-product tables (as in FAISS) err
            // by q.(r - r_hat), first order, hence the looser bound without re-ranking.
            let floor = if metric == Metric::L2 { 0.9 } else { 0.2 };
            assert!(r_pq >= floor, "IVF-PQ recall@1 {r_pq} ({metric})");
            assert!(r_pqr >= 0.95 && r_pqr >= r_pq, "IVF-PQ+R recall@1 {r_pqr} vs {r_pq} ({metric})");
            // Single-query path (parallel over lists) agrees with the batch path.
            let one = pqr.search(&q[..d], 10, 4, 100);
            assert_eq!(ids(&one)[0], ids(&pqr.search(&q, 10, 4, 100))[0]);
        }
    }
}
