//! Running one pooling pipeline on local features that were extracted once per backbone:
//! derive the features the pipeline asks for, train its model on the database, describe
//! database and queries, and rank the database for each query by exact inner product.

use std::time::Instant;

use anyhow::{Context, Result};
use ndarray::Array2;
use rayon::prelude::*;
use vpr_backbone::local::{l2_normalize_rows, LocalFeatures, Mode};
use vpr_pool::model::{self, Model, TrainConfig, TrainingSummary};
use vpr_pool::pipeline::{Layer, LocalTransform, PipelineSpec, Selection};

/// The extraction a set of pipelines needs from one backbone: the mode, and the most features
/// any of them keeps (None = all). Features are always extracted raw and sorted by score, so
/// every pipeline's own selection is a prefix, normalised when it asks for it.
pub fn extraction_for(specs: &[PipelineSpec], mode: Mode) -> Option<usize> {
    let mut most = Some(0usize);
    for s in specs.iter().filter(|s| mode_of(s) == mode) {
        most = match (most, s.selection) {
            (_, Selection::All) | (None, _) => None,
            (Some(m), Selection::TopK(k)) => Some(m.max(k)),
        };
    }
    most
}

/// Dense or sparse extraction for a pipeline.
pub fn mode_of(spec: &PipelineSpec) -> Mode {
    if spec.layer == Layer::Keypoints {
        Mode::Sparse
    } else {
        Mode::Dense
    }
}

/// A pipeline string with its backbone replaced by `backbone`; the layer follows the backbone
/// (EfficientNets have `s16`, XFeat `kp` or `s8`), so preset names work for every backbone.
pub fn for_backbone(spec: &PipelineSpec, backbone: &str) -> PipelineSpec {
    let mut s = spec.clone();
    s.backbone = backbone.to_string();
    s.layer = match (backbone, s.layer) {
        ("xfeat", Layer::S16) => Layer::Keypoints,
        ("xfeat", l) => l,
        (_, _) => Layer::S16,
    };
    s
}

/// The features `spec` sees, from a raw, score-sorted extraction: its top-K prefix, rows
/// L2-normalised unless it pools raw activations. XFeat keypoint descriptors are unit vectors
/// already and are passed as they are, as the backbone does.
pub fn derive(f: &LocalFeatures, spec: &PipelineSpec) -> LocalFeatures {
    let n = match spec.selection {
        Selection::TopK(k) => k.min(f.len()),
        Selection::All => f.len(),
    };
    let mut g = LocalFeatures {
        desc: f.desc.slice(ndarray::s![..n, ..]).to_owned(),
        xy: f.xy.slice(ndarray::s![..n, ..]).to_owned(),
        scale: f.scale[..n].to_vec(),
        score: f.score[..n].to_vec(),
        image_size: f.image_size,
    };
    if spec.local != LocalTransform::Raw && mode_of(spec) == Mode::Dense {
        l2_normalize_rows(&mut g.desc);
    }
    g
}

/// Progress of [`run`].
pub enum Stage<'a> {
    /// A training stage started (local PCA, codebook, ...).
    Training(&'a str),
    /// A k-means iteration finished (iteration, of).
    KMeans(usize, usize),
    /// `n` more images described.
    Described(usize),
    Searching,
}

/// What one pipeline produced.
pub struct MethodOutput {
    pub model: Model,
    pub db: Array2<f32>,
    pub queries: Array2<f32>,
    /// Per query: (database index, inner product), best first.
    pub ranking: Vec<Vec<(usize, f32)>>,
    pub train_seconds: f64,
    pub describe_seconds: f64,
    pub search_seconds: f64,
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
}

/// Train `spec` on the database features, describe both sets and rank.
pub fn run(
    spec: &PipelineSpec,
    db: &[LocalFeatures],
    queries: &[LocalFeatures],
    weights_sha256: &str,
    cfg: &RunConfig,
    progress: &(dyn Fn(Stage) + Sync),
) -> Result<MethodOutput> {
    let t0 = Instant::now();
    let db_f: Vec<LocalFeatures> = db.par_iter().map(|f| derive(f, spec)).collect();
    let q_f: Vec<LocalFeatures> = queries.par_iter().map(|f| derive(f, spec)).collect();
    let summary =
        TrainingSummary { images_listed: db.len(), images_used: db.len(), images_skipped: 0, ..Default::default() };
    let iters = cfg.train.kmeans_iters;
    let model = model::train(
        spec,
        &db_f,
        weights_sha256,
        &cfg.train,
        summary,
        |s| progress(Stage::Training(s)),
        |it| progress(Stage::KMeans(it.iteration + 1, iters)),
    )
    .context("training")?;
    let train_seconds = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let describe = |set: &[LocalFeatures]| -> Result<Array2<f32>> {
        let d = model.header.output_dim;
        let rows: Vec<Vec<f32>> = set
            .par_iter()
            .map(|f| {
                let v = model.describe(f);
                progress(Stage::Described(1));
                v
            })
            .collect::<Result<_>>()?;
        let mut m = Array2::<f32>::zeros((rows.len(), d));
        for (i, r) in rows.iter().enumerate() {
            m.row_mut(i).assign(&ndarray::ArrayView1::from(r.as_slice()));
        }
        Ok(m)
    };
    let db_d = describe(&db_f).context("describing the database")?;
    let q_d = describe(&q_f).context("describing the queries")?;
    let describe_seconds = t1.elapsed().as_secs_f64();
    progress(Stage::Searching);
    let t2 = Instant::now();
    let ranking = rank_with(&cfg.factory, &db_d, &q_d, cfg.top_n, cfg.train.seed)?;
    Ok(MethodOutput {
        model,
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
    rank_with("Flat", db, queries, top_n, seed)
}

/// Ranking through the index named by `factory` (an IVF index probes a quarter of its lists,
/// at least 8).
pub fn rank_with(factory: &str, db: &Array2<f32>, queries: &Array2<f32>, top_n: usize, seed: u64) -> Result<Vec<Vec<(usize, f32)>>> {
    let k = top_n.min(db.nrows());
    if k == 0 || queries.nrows() == 0 {
        return Ok(vec![Vec::new(); queries.nrows()]);
    }
    let index = vpr_index::Index::build(factory, db.view(), vpr_index::Metric::InnerProduct, seed)
        .with_context(|| format!("building a {factory} index over {} database descriptors", db.nrows()))?;
    let nprobe = index.spec().ivf.map_or(1, |n| (n / 4).max(8));
    let (scores, ids) = index.search(queries.view(), k, nprobe)?;
    Ok((0..queries.nrows())
        .map(|q| {
            (0..k).filter(|&j| ids[[q, j]] >= 0).map(|j| (ids[[q, j]] as usize, scores[[q, j]])).collect()
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rank_is_exact_inner_product_order() {
        let db = Array2::from_shape_vec((3, 2), vec![1.0, 0.0, 0.0, 1.0, 0.6, 0.8]).unwrap();
        let q = Array2::from_shape_vec((2, 2), vec![0.0, 1.0, 1.0, 0.1]).unwrap();
        let r = rank(&db, &q, 5, 0).unwrap();
        assert_eq!(r[0].iter().map(|h| h.0).collect::<Vec<_>>(), vec![1, 2, 0]);
        assert_eq!(r[1].iter().map(|h| h.0).collect::<Vec<_>>(), vec![0, 2, 1]);
        assert!((r[1][0].1 - 1.0).abs() < 1e-6);
    }

    #[test]
    fn presets_follow_the_backbone_and_selections_are_prefixes() {
        let gem: PipelineSpec = "gem".parse().unwrap();
        let x = for_backbone(&gem, "xfeat");
        assert_eq!(x.to_string(), "xfeat/kp/all/raw | gem(p=3) | none");
        assert_eq!(x.to_string().parse::<PipelineSpec>().unwrap(), x);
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
