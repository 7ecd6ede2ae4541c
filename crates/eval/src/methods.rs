//! Running one pooling pipeline on local features that were extracted once per backbone: derive
//! the features the pipeline asks for, train its model on (a sample of) the database, describe
//! database and queries in batches, and rank the database for each query by exact inner
//! product — streaming features from their source, so memory holds only the descriptors.

use std::time::Instant;

use anyhow::{Context, Result};
use ndarray::Array2;
use vpr_core::memory::Budget;
use vpr_core::{l2_normalize_rows, LocalFeatures, Mode};
use vpr_pool::model::{ModelHeader, TrainingSummary};
use vpr_pool::pipeline::{LocalTransform, PipelineSpec, Selection};
use vpr_pool::train::{self, FeatureSource, TrainConfig, TrainEvent};

/// The extraction a set of pipelines needs from one backbone: the most features any of them
/// keeps (None = all). Features are always extracted raw and sorted by score, so every
/// pipeline's own selection is a prefix, normalised when it asks for it.
pub fn extraction_for(specs: &[PipelineSpec], mode: Mode) -> Option<usize> {
    let mut most = Some(0usize);
    for s in specs.iter().filter(|s| s.layer.mode() == mode) {
        most = match (most, s.selection) {
            (_, Selection::All) | (None, _) => None,
            (Some(m), Selection::TopK(k)) => Some(m.max(k)),
        };
    }
    most
}

/// The features `spec` sees, from a raw, score-sorted extraction: its top-K prefix, rows
/// L2-normalised unless it pools raw activations. XFeat keypoint descriptors are unit vectors
/// already and are passed as they are, as the backbone does.
pub fn derive(f: &LocalFeatures, spec: &PipelineSpec) -> LocalFeatures {
    let n = match spec.selection {
        Selection::TopK(k) => k.min(f.len()),
        Selection::All => f.len(),
    };
    let mut g = f.prefix(n);
    if spec.local != LocalTransform::Raw && spec.layer.mode() == Mode::Dense {
        l2_normalize_rows(&mut g.desc);
    }
    g
}

/// A source of raw extractions seen through a pipeline's selection ([`derive`]).
pub struct Derived<'a, S: FeatureSource + ?Sized> {
    pub raw: &'a S,
    pub spec: &'a PipelineSpec,
}

impl<S: FeatureSource + ?Sized> FeatureSource for Derived<'_, S> {
    fn len(&self) -> usize {
        self.raw.len()
    }
    fn get(&self, i: usize) -> Result<LocalFeatures> {
        Ok(derive(&self.raw.get(i)?, self.spec))
    }
}

/// Progress of [`run`].
pub enum Stage<'a> {
    /// A training stage started or advanced.
    Training(TrainEvent<'a>),
    /// Describing `total` images of `set` ("database" or "queries") starts.
    Describing { set: &'a str, total: usize },
    /// `n` more images described.
    Described(usize),
    Searching,
}

/// What one pipeline produced.
pub struct MethodOutput {
    pub model: ModelHeader,
    pub db: Array2<f32>,
    /// None when the queries are the database images (leave-one-out): their descriptors are `db`.
    pub queries: Option<Array2<f32>>,
    /// Per query: (database index, inner product), best first.
    pub ranking: Vec<Vec<(usize, f32)>>,
    pub train_seconds: f64,
    pub describe_seconds: f64,
    pub search_seconds: f64,
}

impl MethodOutput {
    pub fn query_descriptors(&self) -> &Array2<f32> {
        self.queries.as_ref().unwrap_or(&self.db)
    }
}

/// Settings of [`run`].
#[derive(Debug, Clone)]
pub struct RunConfig {
    pub train: TrainConfig,
    /// Results kept per query.
    pub top_n: usize,
    /// Search structure (vpr-index factory string): `Flat` is exact; a compressed one (`PQ32`,
    /// `IVF16,PQ32+R`, ...) shows what compression costs in recall on the same descriptors.
    pub factory: String,
    /// Images described per batch.
    pub batch: usize,
}

/// Train `spec` on the database features, describe both sets and rank. `queries` None: the
/// queries are the database images themselves (leave-one-out). `exclude[q]` (sorted) lists the
/// database images query `q` must never be matched with.
pub fn run(
    spec: &PipelineSpec,
    db: &dyn FeatureSource,
    queries: Option<&dyn FeatureSource>,
    weights_sha256: &str,
    cfg: &RunConfig,
    exclude: Option<&[Vec<usize>]>,
    progress: &(dyn Fn(Stage) + Sync),
) -> Result<MethodOutput> {
    let t0 = Instant::now();
    let db_f = Derived { raw: db, spec };
    let summary = TrainingSummary { images_listed: db.len(), ..Default::default() };
    let model = train::train(spec, &db_f, weights_sha256, &cfg.train, summary, &|e| progress(Stage::Training(e))).context("training")?;
    let train_seconds = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let d = model.header.output_dim;
    let n_q = queries.map_or(0, |q| q.len());
    // The descriptors, and the copy the exact index holds while ranking.
    let need = ((2 * db.len() + n_q) * d * 4) as u64;
    cfg.train
        .memory
        .check(
            &format!("describing {} database and {n_q} query images at {d} dimensions", db.len()),
            need,
            "choose a pipeline with a reduction (e.g. `| pca-w(2048)`) or a subset (--stride)",
        )
        .map_err(anyhow::Error::msg)?;
    let describe = |set: &str, src: &dyn FeatureSource| -> Result<Array2<f32>> {
        progress(Stage::Describing { set, total: src.len() });
        let derived = Derived { raw: src, spec };
        let mut out = Array2::<f32>::zeros((src.len(), d));
        let ids: Vec<usize> = (0..src.len()).collect();
        for chunk in ids.chunks(cfg.batch.max(1)) {
            use rayon::prelude::*;
            let feats: Vec<LocalFeatures> = chunk.par_iter().map(|&i| derived.get(i)).collect::<Result<_>>()?;
            let rows = model.describe_batch(&feats)?;
            out.slice_mut(ndarray::s![chunk[0]..chunk[0] + chunk.len(), ..]).assign(&rows);
            progress(Stage::Described(chunk.len()));
        }
        Ok(out)
    };
    let db_d = describe("database", db).context("describing the database")?;
    let q_d = match queries {
        Some(q) => Some(describe("queries", q).context("describing the queries")?),
        None => None,
    };
    let describe_seconds = t1.elapsed().as_secs_f64();
    progress(Stage::Searching);
    let t2 = Instant::now();
    let ranking = rank_excluding(&cfg.factory, &db_d, q_d.as_ref().unwrap_or(&db_d), cfg.top_n, cfg.train.seed, exclude)?;
    Ok(MethodOutput {
        model: model.header,
        db: db_d,
        queries: q_d,
        ranking,
        train_seconds,
        describe_seconds,
        search_seconds: t2.elapsed().as_secs_f64(),
    })
}

/// Exact inner-product ranking of `db` for each query (vpr-index's flat index), the best
/// `top_n` (or the whole database if smaller).
pub fn rank(db: &Array2<f32>, queries: &Array2<f32>, top_n: usize, seed: u64) -> Result<Vec<Vec<(usize, f32)>>> {
    rank_excluding("Flat", db, queries, top_n, seed, None)
}

/// Ranking through the index named by `factory` (an IVF index probes a quarter of its lists,
/// at least 8). With `exclude`, each query's excluded database images are dropped and the list
/// still holds `top_n` results: the search asks for as many more as the longest exclusion list.
pub fn rank_excluding(
    factory: &str,
    db: &Array2<f32>,
    queries: &Array2<f32>,
    top_n: usize,
    seed: u64,
    exclude: Option<&[Vec<usize>]>,
) -> Result<Vec<Vec<(usize, f32)>>> {
    let extra = exclude.map_or(0, |e| e.iter().map(Vec::len).max().unwrap_or(0));
    let k = (top_n + extra).min(db.nrows());
    if k == 0 || queries.nrows() == 0 {
        return Ok(vec![Vec::new(); queries.nrows()]);
    }
    let index = vpr_index::Index::build(factory, db.view(), vpr_index::Metric::InnerProduct, seed)
        .with_context(|| format!("building a {factory} index over {} database descriptors", db.nrows()))?;
    let nprobe = index.spec().ivf.map_or(1, |n| (n / 4).max(8));
    let (scores, ids) = index.search(queries.view(), k, nprobe)?;
    Ok((0..queries.nrows())
        .map(|q| {
            let skip = exclude.map(|e| &e[q][..]).unwrap_or(&[]);
            (0..k)
                .filter(|&j| ids[[q, j]] >= 0)
                .map(|j| (ids[[q, j]] as usize, scores[[q, j]]))
                .filter(|(i, _)| skip.binary_search(i).is_err())
                .take(top_n)
                .collect()
        })
        .collect())
}

/// A budget for a run: `limit` bytes, or what the machine has.
pub fn budget(limit: Option<u64>) -> Budget {
    Budget::new(limit)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rank_is_exact_inner_product_order_and_skips_exclusions() {
        let db = Array2::from_shape_vec((3, 2), vec![1.0, 0.0, 0.0, 1.0, 0.6, 0.8]).unwrap();
        let q = Array2::from_shape_vec((2, 2), vec![0.0, 1.0, 1.0, 0.1]).unwrap();
        let r = rank(&db, &q, 5, 0).unwrap();
        assert_eq!(r[0].iter().map(|h| h.0).collect::<Vec<_>>(), vec![1, 2, 0]);
        assert_eq!(r[1].iter().map(|h| h.0).collect::<Vec<_>>(), vec![0, 2, 1]);
        assert!((r[1][0].1 - 1.0).abs() < 1e-6);
        // Leave-one-out style: query 0 may not see item 1, query 1 not item 0; two results each.
        let ex = vec![vec![1], vec![0]];
        let r = rank_excluding("Flat", &db, &q, 2, 0, Some(&ex)).unwrap();
        assert_eq!(r[0].iter().map(|h| h.0).collect::<Vec<_>>(), vec![2, 0]);
        assert_eq!(r[1].iter().map(|h| h.0).collect::<Vec<_>>(), vec![2, 1]);
    }

    #[test]
    fn selections_are_prefixes() {
        let gem: PipelineSpec = "gem".parse().unwrap();
        let vlad: PipelineSpec = "vlad".parse().unwrap();
        assert_eq!(extraction_for(&[vlad.clone()], Mode::Dense), Some(1000));
        assert_eq!(extraction_for(&[vlad.clone(), gem.clone()], Mode::Dense), None);
        let f = LocalFeatures {
            desc: Array2::from_shape_vec((3, 2), vec![3.0, 4.0, 1.0, 0.0, 0.0, 2.0]).unwrap(),
            xy: Array2::zeros((3, 2)),
            scale: vec![16.0; 3],
            score: vec![5.0, 1.0, 2.0],
            image_size: (32, 32),
        };
        let mut top2 = vlad.clone();
        top2.selection = Selection::TopK(2);
        let g = derive(&f, &top2);
        assert_eq!(g.desc.as_slice().unwrap(), &[0.6, 0.8, 1.0, 0.0]);
        assert_eq!(derive(&f, &gem).desc, f.desc);
    }
}
