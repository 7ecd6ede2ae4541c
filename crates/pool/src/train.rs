//! Training a pipeline from the local features of a training set, in bounded memory.
//!
//! A city has hundreds of thousands of images; holding every image's features, pooled vectors and
//! copies of them at once does not fit a machine (SPVP's 215,040-D vectors of 4,096 images alone
//! are 3.5 GB per copy). Training therefore
//!
//! * uses at most [`TrainConfig::max_images`] images, a seeded sample recorded in the model (the
//!   paper trains its PCA on a subset too);
//! * streams local features from a [`FeatureSource`] (a disk cache, the network, memory) in
//!   batches, one pass per stage, keeping only what the stage learns from: a bounded sample of
//!   local features for the local PCA and the codebook, word counts for BoW's IDF, and the pooled
//!   training vectors for the descriptor PCA;
//! * checks each stage's memory against a [`Budget`] before it starts, and stops with an error
//!   naming the stage and a setting that fits.
//!
//! Every random choice is seeded: the image sample, the per-image feature samples, k-means++ and
//! the randomised PCA.

use crate::local::{l2_normalize_rows, LocalFeatures};
use crate::methods::{Idf, PoolingMethod, PyramidLayout, SpvpPca};
use crate::pooled::PooledMatrix;
use ndarray::Array2;
use crate::model::{apply_local, pool_one, Model, ModelHeader, ReductionModel, TrainingSummary, FORMAT_VERSION};
use crate::pipeline::{LocalTransform, PipelineSpec, Reduction};
use anyhow::{anyhow, bail, Context, Result};
use rand::seq::index;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::collections::BTreeMap;
use vpr_core::memory::{human_bytes, Budget};
use vpr_linalg::kmeans::{Codebook, KMeansConfig};
use vpr_linalg::pca::{Pca, PcaConfig};

/// Where training reads the local features of its images, one image at a time (in parallel).
pub trait FeatureSource: Sync {
    /// Number of images.
    fn len(&self) -> usize;
    /// The features of image `i`, as the pipeline sees them (its selection and normalisation
    /// applied); an error names the image.
    fn get(&self, i: usize) -> Result<LocalFeatures>;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl FeatureSource for [LocalFeatures] {
    fn len(&self) -> usize {
        <[LocalFeatures]>::len(self)
    }
    fn get(&self, i: usize) -> Result<LocalFeatures> {
        self.get(i).cloned().ok_or_else(|| anyhow!("no image {i}"))
    }
}

/// Training settings besides the pipeline.
#[derive(Debug, Clone)]
pub struct TrainConfig {
    pub seed: u64,
    pub max_side: u32,
    /// Training images used at most (a seeded sample of the source).
    pub max_images: usize,
    /// Local features sampled for the codebook (the paper: 10M).
    pub max_codebook_features: usize,
    /// Local features sampled for the local PCA.
    pub max_local_pca_features: usize,
    pub kmeans_iters: usize,
    /// Images read per batch of a streaming pass.
    pub batch: usize,
    pub memory: Budget,
}

/// Default number of training images: enough for a 2048-component PCA with room to spare, and
/// what the paper's configuration trains on in minutes here.
pub const DEFAULT_MAX_IMAGES: usize = 10_000;

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            seed: 0,
            max_side: 640,
            max_images: DEFAULT_MAX_IMAGES,
            max_codebook_features: 10_000_000,
            max_local_pca_features: 1_000_000,
            kmeans_iters: 25,
            batch: 256,
            memory: Budget::new(None),
        }
    }
}

/// What training reports as it goes.
#[derive(Debug, Clone, Copy)]
pub enum TrainEvent<'a> {
    /// A stage starts; `items` images (or iterations) will be reported for it.
    Stage { name: &'a str, items: usize },
    /// `n` more items of the current stage are done.
    Advance(usize),
}

/// A seeded sample of `k` of `0..n`, in increasing order (all of them when `k >= n`).
/// Peak bytes of the descriptor-PCA stage for `n` training vectors of dimension `d` reduced to
/// `k`: the pooled matrix (f16 when wide, see [`PooledMatrix`]) plus the solver's working set —
/// the Gram (`n x n`, f64 and an f32 copy) or covariance (`d x d`) matrix, one column block and
/// the `k x d` components.
pub fn reduction_bytes(n: usize, d: usize, k: usize, per_patch: bool) -> u64 {
    let (n64, d64, k64) = (n as u64, d as u64, k.min(n).min(d) as u64);
    let storage = n64 * d64 * PooledMatrix::bytes_per_value(n, d);
    if per_patch {
        // One patch at a time: its rows as f32 plus that PCA's working set.
        return storage + n64 * 10_240 * 4 * 2 + 12 * n64.min(10_240).pow(2);
    }
    let m = n64.min(d64);
    let block = n64 * 4096.min(d64) * 4;
    storage + 12 * m * m + block + k64 * d64 * 4
}

/// The PCA configuration of a reduction with whitening power `whiten` (0: none).
fn pca_config(dim: usize, whiten: f32, seed: u64) -> PcaConfig {
    PcaConfig { whiten_power: if whiten > 0.0 { whiten } else { 1.0 }, ..PcaConfig::new(dim, whiten > 0.0, seed) }
}

pub fn sample_indices(n: usize, k: usize, seed: u64) -> Vec<usize> {
    if k >= n {
        return (0..n).collect();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a11_5e1e);
    let mut v = index::sample(&mut rng, n, k).into_vec();
    v.sort_unstable();
    v
}

/// Rows of `desc` (at most `quota`, a sample seeded by the image) appended to `out`.
fn take_rows(desc: &Array2<f32>, quota: usize, seed: u64, out: &mut Vec<f32>) -> usize {
    let n = desc.nrows();
    if n <= quota {
        out.extend(desc.iter().copied());
        return n;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut rows = index::sample(&mut rng, n, quota).into_vec();
    rows.sort_unstable();
    for r in &rows {
        out.extend(desc.row(*r).iter().copied());
    }
    quota
}

/// Streams the images `ids` of `source` in batches (each loaded in parallel) to `f(first, batch)`,
/// where `first` is the position in `ids` of the batch's first image.
fn for_each_batch(
    source: &(impl FeatureSource + ?Sized),
    ids: &[usize],
    batch: usize,
    on: &(dyn Fn(TrainEvent) + Sync),
    mut f: impl FnMut(usize, Vec<LocalFeatures>) -> Result<()>,
) -> Result<()> {
    for (b, chunk) in ids.chunks(batch.max(1)).enumerate() {
        let feats: Vec<LocalFeatures> = chunk.par_iter().map(|&i| source.get(i)).collect::<Result<_>>()?;
        f(b * batch.max(1), feats)?;
        on(TrainEvent::Advance(chunk.len()));
    }
    Ok(())
}

/// Train every learned part of `spec` from the local features of `source` (already derived for
/// the pipeline). Uses at most `cfg.max_images` images and streams them stage by stage.
pub fn train(
    spec: &PipelineSpec,
    source: &(impl FeatureSource + ?Sized),
    backbone_weights_sha256: &str,
    cfg: &TrainConfig,
    mut summary: TrainingSummary,
    on: &(dyn Fn(TrainEvent) + Sync),
) -> Result<Model> {
    let start = std::time::Instant::now();
    if source.is_empty() {
        bail!("no training images could be read");
    }
    let ids = sample_indices(source.len(), cfg.max_images.max(1), cfg.seed);
    let n = ids.len();
    summary.images_used = n;
    summary.max_images = cfg.max_images;
    let seed_of = |i: usize, stage: u64| cfg.seed ^ (stage << 56) ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);

    // Local PCA: a bounded sample of L2-normalised raw descriptors.
    let mut local_pca = None;
    if let LocalTransform::Pca(d) = spec.local {
        let quota = cfg.max_local_pca_features.div_ceil(n).max(1);
        on(TrainEvent::Stage { name: "local PCA: sampling features", items: n });
        let mut rows = Vec::new();
        let mut dim = 0;
        let mut total = 0usize;
        for_each_batch(source, &ids, cfg.batch, on, |first, feats| {
            for (j, f) in feats.into_iter().enumerate() {
                total += f.len();
                if f.is_empty() {
                    continue;
                }
                dim = f.dim();
                let mut desc = f.desc;
                l2_normalize_rows(&mut desc);
                let need = (rows.len() + quota.min(desc.nrows()) * dim) * 4;
                cfg.memory
                    .check("local PCA sample", need as u64, "lower the local-PCA sample (max_local_pca_features)")
                    .map_err(anyhow::Error::msg)?;
                take_rows(&desc, quota, seed_of(ids[first + j], 1), &mut rows);
            }
            Ok(())
        })?;
        summary.local_features = total;
        if dim == 0 {
            bail!("the training images have no local features");
        }
        if d > dim {
            bail!("local PCA to {d} dimensions, but the features have only {dim}");
        }
        let sample = Array2::from_shape_vec((rows.len() / dim, dim), rows)?;
        summary.local_pca_samples = sample.nrows();
        on(TrainEvent::Stage { name: "local PCA: fitting", items: 0 });
        local_pca = Some(Pca::fit_with(sample.view(), &PcaConfig::new(d.min(sample.nrows()), false, cfg.seed))?);
    }

    // Codebook: a bounded sample of (locally reduced) descriptors, then k-means.
    let mut codebook = None;
    if spec.needs_codebook() {
        let quota = cfg.max_codebook_features.div_ceil(n).max(1);
        on(TrainEvent::Stage { name: "codebook: sampling features", items: n });
        let mut rows = Vec::new();
        let mut dim = 0;
        let mut total = 0usize;
        for_each_batch(source, &ids, cfg.batch, on, |first, feats| {
            let derived: Vec<LocalFeatures> = feats.par_iter().map(|f| apply_local(local_pca.as_ref(), f)).collect::<Result<_>>()?;
            for (j, f) in derived.iter().enumerate() {
                total += f.len();
                if f.is_empty() {
                    continue;
                }
                dim = f.dim();
                let need = (rows.len() + quota.min(f.len()) * dim) * 4;
                cfg.memory
                    .check("codebook sample", need as u64, "lower --codebook-samples")
                    .map_err(anyhow::Error::msg)?;
                take_rows(&f.desc, quota, seed_of(ids[first + j], 2), &mut rows);
            }
            Ok(())
        })?;
        if summary.local_features == 0 {
            summary.local_features = total;
        }
        if dim == 0 || rows.len() / dim < spec.k {
            bail!("{} local features are too few for a {}-word codebook", rows.len() / dim.max(1), spec.k);
        }
        let sample = Array2::from_shape_vec((rows.len() / dim, dim), rows)?;
        summary.codebook_samples = sample.nrows();
        on(TrainEvent::Stage { name: "codebook: k-means", items: cfg.kmeans_iters });
        let kc = KMeansConfig { max_iters: cfg.kmeans_iters, seed: cfg.seed, ..KMeansConfig::default() };
        let (cb, inertia) = Codebook::train_with(sample.view(), spec.k, &kc, |_| on(TrainEvent::Advance(1)))?;
        summary.kmeans_inertia = inertia;
        codebook = Some(cb);
    }

    // BoW: document frequencies of the words.
    let mut idf = None;
    if spec.pooling == PoolingMethod::Bow {
        let cb = codebook.as_ref().ok_or_else(|| anyhow!("BoW needs a codebook"))?;
        on(TrainEvent::Stage { name: "BoW: word frequencies", items: n });
        let mut words: Vec<Vec<u32>> = Vec::with_capacity(n);
        for_each_batch(source, &ids, cfg.batch, on, |_, feats| {
            let w: Vec<Vec<u32>> = feats
                .par_iter()
                .map(|f| {
                    let g = apply_local(local_pca.as_ref(), f)?;
                    let mut w = cb.assign(g.desc.view())?;
                    // IDF counts documents, so each word once per image.
                    w.sort_unstable();
                    w.dedup();
                    Ok(w)
                })
                .collect::<Result<_>>()?;
            words.extend(w);
            Ok(())
        })?;
        idf = Some(Idf::fit(words.iter().map(|w| w.as_slice()), spec.k)?);
    }

    // Descriptor reduction: pool the training images, then fit.
    let mut reduction = None;
    let local_dim = codebook.as_ref().map(|c| c.dim());
    let pooled_dim = |first: &LocalFeatures| -> Result<usize> {
        let g = apply_local(local_pca.as_ref(), first)?;
        Ok(pool_one(spec, codebook.as_ref(), idf.as_ref(), &g)?.len())
    };
    let mut output_dim = None;
    if let Reduction::Pca { dim: want, whiten } | Reduction::PatchPca { dim: want, whiten } = spec.reduction {
        let d = pooled_dim(&source.get(ids[0])?)?;
        let need = reduction_bytes(n, d, want, matches!(spec.reduction, Reduction::PatchPca { .. }));
        let fits = (1..=n).rev().step_by((n / 64).max(1)).find(|&m| reduction_bytes(m, d, want, false) <= cfg.memory.bytes).unwrap_or(1);
        cfg.memory
            .check(
                &format!("descriptor PCA ({n} training vectors of {d} dimensions)"),
                need,
                &format!("train on at most {fits} images (--train-images {fits}) or choose a smaller pooling"),
            )
            .map_err(anyhow::Error::msg)?;
        on(TrainEvent::Stage { name: "descriptor PCA: pooling", items: n });
        let mut m = PooledMatrix::zeros(n, d);
        for_each_batch(source, &ids, cfg.batch, on, |first, feats| {
            let rows: Vec<Vec<f32>> = feats
                .par_iter()
                .map(|f| {
                    let g = apply_local(local_pca.as_ref(), f)?;
                    pool_one(spec, codebook.as_ref(), idf.as_ref(), &g)
                })
                .collect::<Result<_>>()?;
            for (j, v) in rows.iter().enumerate() {
                m.set_row(first + j, v);
            }
            Ok(())
        })?;
        summary.reduction_samples = n;
        summary.reduction_dim_requested = want;
        on(TrainEvent::Stage { name: "descriptor PCA: fitting", items: 0 });
        // Centred, n vectors span at most n - 1 directions: with fewer training images than the
        // requested dimension the model keeps n - 1 and records it (a component without variance
        // would only carry noise, amplified by whitening).
        let most = n.saturating_sub(1).max(1);
        if let Reduction::PatchPca { .. } = spec.reduction {
            let PoolingMethod::Spvp { levels, .. } = &spec.pooling else { bail!("patch PCA applies to SPVP only") };
            let cb = codebook.as_ref().ok_or_else(|| anyhow!("SPVP without codebook"))?;
            let layout = PyramidLayout::new(levels, cb.k(), cb.dim())?;
            let used = want.min(most).min(layout.block_dim());
            let bd = layout.block_dim();
            let sp = SpvpPca::fit_per_patch_blocks(n, &layout, &pca_config(used, whiten, cfg.seed), &|i, q| m.block(i, q * bd, (q + 1) * bd))?;
            summary.reduction_dim_used = used;
            output_dim = Some(sp.output_dim());
            reduction = Some(ReductionModel::Patch(sp));
        } else {
            let used = want.min(most).min(d);
            let p = m
                .fit_pca(&pca_config(used, whiten, cfg.seed))
                .with_context(|| format!("PCA of {n} x {d} to {used} ({} as {})", human_bytes((n * d) as u64 * PooledMatrix::bytes_per_value(n, d)), if PooledMatrix::bytes_per_value(n, d) == 2 { "f16" } else { "f32" }))?;
            summary.reduction_dim_used = used;
            summary.reduction_explained_variance = Some(p.explained_variance_ratio);
            output_dim = Some(p.dim_out());
            reduction = Some(ReductionModel::Pca(p));
        }
    }
    let output_dim = match output_dim {
        Some(d) => d,
        None => pooled_dim(&source.get(ids[0])?)?,
    };
    let _ = local_dim;
    summary.seconds = start.elapsed().as_secs_f64();
    let header = ModelHeader {
        format_version: FORMAT_VERSION,
        vpr_version: env!("CARGO_PKG_VERSION").into(),
        pipeline: spec.clone(),
        backbone_weights_sha256: backbone_weights_sha256.into(),
        max_side: cfg.max_side,
        seed: cfg.seed,
        output_dim,
        training: summary,
        pcas: BTreeMap::new(),
    };
    let mut model = Model { header, local_pca, codebook, idf, reduction };
    model.header.pcas = model.pcas().into_iter().map(|(n, p)| (n, (p.whiten, p.whiten_eps))).collect();
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_samples_are_seeded_sorted_and_bounded() {
        let a = sample_indices(1000, 10, 3);
        assert_eq!(a.len(), 10);
        assert!(a.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(a, sample_indices(1000, 10, 3));
        assert_ne!(a, sample_indices(1000, 10, 4));
        assert_eq!(sample_indices(5, 10, 0), vec![0, 1, 2, 3, 4]);
    }

    #[test]
    fn a_stage_that_does_not_fit_says_which_and_what_fits() {
        let feats = crate::model::tests::features();
        let spec: PipelineSpec = "effnet-lite0/s16/top1000/pca8 | spvp(1,2,4;k=8) | pca-w(4)".parse().unwrap();
        let cfg = TrainConfig { kmeans_iters: 2, memory: Budget { bytes: 100_000 }, ..Default::default() };
        let err = train(&spec, &feats[..], "abc", &cfg, TrainingSummary::default(), &|_| {}).unwrap_err().to_string();
        assert!(err.contains("descriptor PCA (12 training vectors of 1344 dimensions) needs about"), "{err}");
        assert!(err.contains("--train-images"), "{err}");
        // With room, the same training works, and a cap on images is honoured and recorded.
        let cfg = TrainConfig { kmeans_iters: 2, max_images: 7, ..Default::default() };
        let m = train(&spec, &feats[..], "abc", &cfg, TrainingSummary::default(), &|_| {}).unwrap();
        assert_eq!((m.header.training.images_used, m.header.training.max_images), (7, 7));
        assert_eq!(m.header.training.reduction_samples, 7);
    }
}
