//! Filling an index directory from images: describe, commit in batches, train the search
//! structure.
//!
//! A city takes hours to describe, so the build is resumable at batch granularity: every
//! `commit_every` images become one committed segment (see [`vpr_index::store`]); images whose id
//! or path is already committed are skipped *before* the CNN runs, so a resumed build only pays
//! for what it has not done. An image that cannot be read is reported and left out (and retried
//! by the next run, which reports it again if it is still broken).

use crate::artefact;
use anyhow::{bail, Context, Result};
use ndarray::Array2;
use std::path::{Path, PathBuf};
use vpr_backbone::{pipeline::extract_images, Backbone, Head, SessionOptions};
use vpr_core::{LocalFeatures, Place};
use vpr_index::{IndexSpec, IndexWriter, LocalFeaturesMeta, Metric, StoredFeatures};
use vpr_pool::model::Model;
use vpr_verify::RerankSpec;

#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// Search structure for a new index (factory string: `Flat`, `IVF1024,PQ64+R`, ...).
    pub factory: String,
    /// Images per committed segment: what an interruption can lose.
    pub commit_every: usize,
    /// Images per network call.
    pub batch: usize,
    pub threads: usize,
    /// Seed of the search structure's training (k-means, PQ).
    pub seed: u64,
    /// Train the factory's structure after adding (ignored for `Flat`/`FlatF16`, which need none).
    pub train: bool,
    /// Train again even if the index already has a trained structure.
    pub retrain: bool,
    /// Keep every image's local features for this re-ranking (a new index only; an existing
    /// index keeps what it was built with).
    pub local_features: Option<RerankSpec>,
}

impl Default for BuildOptions {
    fn default() -> Self {
        BuildOptions { factory: "Flat".into(), commit_every: 256, batch: 8, threads: 2, seed: 1, train: true, retrain: false, local_features: None }
    }
}

/// Progress events for a progress bar.
#[derive(Clone, Debug)]
pub enum BuildProgress {
    /// `todo` of `total` images still need describing.
    Start { total: usize, todo: usize },
    /// One more image handled (described or failed).
    Image,
    /// A batch was committed; the index now holds `len` items.
    Committed { len: usize },
    /// Training the search structure on `len` vectors.
    Training { len: usize },
}

#[derive(Clone, Debug, Default)]
pub struct BuildReport {
    pub total: usize,
    /// Committed by an earlier run (or listed twice).
    pub already: usize,
    pub added: usize,
    pub failed: Vec<(PathBuf, String)>,
    pub len: usize,
    pub trained: bool,
}

/// True for factories whose search structure needs training (anything beyond a flat scan).
pub fn needs_training(factory: &str) -> Result<bool> {
    let spec: IndexSpec = factory.parse()?;
    Ok(spec.ivf.is_some() || spec.opq.is_some() || spec.pq_m().is_some())
}

/// Opens the index in `dir`, or creates it with `model`; returns its writer, its model and the
/// local features it keeps.
fn open_writer(dir: &Path, model: Option<&Path>, opts: &BuildOptions) -> Result<(IndexWriter, Model, Option<RerankSpec>)> {
    let meta_path = dir.join(vpr_index::store::META_FILE);
    // The model file is read, parsed and hashed once: the given file when there is one (it must be
    // the index's own), else the index's copy, checked against its record.
    let (writer, model) = if meta_path.exists() {
        let w = IndexWriter::open(dir)?;
        let model = match model {
            Some(m) => {
                let (parsed, bytes) = artefact::read_model(m)?;
                let rec = artefact::record(&parsed, &bytes);
                if rec.sha256 != w.meta().model.sha256 {
                    bail!(
                        "{}: this index was built with another model ({} in {}); add images with that model or build a new index",
                        m.display(),
                        w.meta().model.sha256,
                        artefact::model_path(dir).display()
                    );
                }
                parsed
            }
            None => artefact::load(dir, &w.meta().model)?,
        };
        (w, model)
    } else {
        let Some(m) = model else { bail!("{}: no index here yet; give the model to build one with", dir.display()) };
        let (parsed, bytes) = artefact::read_model(m)?;
        let rec = artefact::record(&parsed, &bytes);
        artefact::install(dir, &bytes)?;
        let lf = match &opts.local_features {
            None => None,
            Some(r) => {
                let dim = r.backbone.channels(r.layer()).with_context(|| format!("{r}: no local descriptors"))?;
                Some(LocalFeaturesMeta { spec: r.to_string(), dim })
            }
        };
        let w = IndexWriter::open_or_create_with(dir, &opts.factory, Metric::InnerProduct, parsed.header.output_dim, rec, lf)?;
        (w, parsed)
    };
    // The local features this index keeps, by its own record.
    let keep: Option<RerankSpec> = match &writer.meta().local_features {
        None => None,
        Some(lf) => Some(lf.spec.parse().map_err(|e: String| anyhow::anyhow!("{}: {e}", meta_path.display()))?),
    };
    if let (Some(want), Some(have)) = (&opts.local_features, &keep) {
        if want.backbone != have.backbone || want.features != have.features {
            bail!("{}: the index keeps the local features of {have}, not {want}; build a new index to change them", dir.display());
        }
    }
    Ok((writer, model, keep))
}

/// Adds `images` to the index in `dir`, creating it with `model` if it does not exist yet. With
/// an existing index, `model` may be omitted; if given it must be byte-identical to the index's.
pub fn add_images(
    home: &Path,
    dir: &Path,
    model: Option<&Path>,
    images: &[Place],
    opts: &BuildOptions,
    mut progress: impl FnMut(BuildProgress),
) -> Result<BuildReport> {
    let (mut writer, model, keep) = open_writer(dir, model, opts)?;
    let fresh = fresh(&writer, images);
    let mut report = BuildReport { total: images.len(), already: images.len() - fresh.len(), ..Default::default() };
    let todo: Vec<&Place> = fresh.iter().map(|&i| &images[i]).collect();
    progress(BuildProgress::Start { total: images.len(), todo: todo.len() });

    if !todo.is_empty() {
        let kind = model.spec().backbone;
        let mut net = Backbone::load(home, kind, Head::LocalFeatures, SessionOptions { threads: opts.threads })?;
        model.check_backbone(kind, &net.weights_sha256).with_context(|| artefact::model_path(dir).display().to_string())?;
        let cfg = model.extract_config();
        let limits = vpr_data::ImageLimits::default();
        // The re-ranking features come from their own network (XFeat), when the index keeps them.
        let mut lf_net = match &keep {
            Some(r) => Some(Backbone::load(home, r.backbone, Head::LocalFeatures, SessionOptions { threads: opts.threads })?),
            None => None,
        };
        for chunk in todo.chunks(opts.commit_every.max(1)) {
            let paths: Vec<PathBuf> = chunk.iter().map(|im| PathBuf::from(&im.path)).collect();
            let mut feats: Vec<(usize, LocalFeatures)> = Vec::with_capacity(chunk.len());
            extract_images(&mut net, &paths, cfg, opts.batch, limits, |i, r| {
                progress(BuildProgress::Image);
                match r {
                    Ok(f) => feats.push((i, f)),
                    Err(e) => report.failed.push((paths[i].clone(), e)),
                }
                Ok(())
            })?;
            let mut stored: Vec<Option<StoredFeatures>> = vec![None; chunk.len()];
            if let (Some(r), Some(lnet)) = (&keep, lf_net.as_mut()) {
                let ok: Vec<usize> = feats.iter().map(|(i, _)| *i).collect();
                let ok_paths: Vec<PathBuf> = ok.iter().map(|&i| paths[i].clone()).collect();
                extract_images(lnet, &ok_paths, r.extract_config(cfg.max_side), opts.batch, limits, |j, res| {
                    match res {
                        Ok(f) => stored[ok[j]] = Some(store_features(&f)),
                        Err(e) => report.failed.push((ok_paths[j].clone(), format!("local features for re-ranking: {e}"))),
                    }
                    Ok(())
                })?;
            }
            let d = model.header.output_dim;
            let mut data = Vec::with_capacity(feats.len() * d);
            let mut items = Vec::with_capacity(feats.len());
            let mut kept = Vec::new();
            for (i, f) in &feats {
                if keep.is_some() && stored[*i].is_none() {
                    continue; // its failure is reported above
                }
                match model.describe(f) {
                    Ok(v) => {
                        data.extend_from_slice(&v);
                        items.push(chunk[*i].clone());
                        if let Some(s) = stored[*i].take() {
                            kept.push(s);
                        }
                    }
                    Err(e) => report.failed.push((paths[*i].clone(), format!("{e:#}"))),
                }
            }
            let vectors = Array2::from_shape_vec((items.len(), d), data)?;
            let r = writer.add_with(vectors.view(), &items, keep.as_ref().map(|_| kept.as_slice()))?;
            report.added += r.added;
            report.already += r.skipped;
            progress(BuildProgress::Committed { len: writer.len() });
        }
    }
    finish(&mut writer, opts, report, &mut progress)
}

/// The positions in `items` still to add: not committed by an earlier run, and the first of
/// any listed twice.
fn fresh(writer: &IndexWriter, items: &[Place]) -> Vec<usize> {
    let mut seen = std::collections::HashSet::new();
    (0..items.len()).filter(|&i| !writer.is_committed(&items[i]) && seen.insert(items[i].id.as_str())).collect()
}

/// Trains the search structure when the factory needs one and it has not been trained yet (or
/// `retrain` asks): an already trained structure takes later images into its lists on load
/// (`IndexReader::index`); retraining is only asked for explicitly, as it changes the quantisers.
fn finish(writer: &mut IndexWriter, opts: &BuildOptions, mut report: BuildReport, progress: &mut impl FnMut(BuildProgress)) -> Result<BuildReport> {
    report.len = writer.len();
    let factory = writer.meta().factory.clone();
    if opts.train && needs_training(&factory)? && report.len > 0 && (writer.meta().trained.is_none() || opts.retrain) {
        progress(BuildProgress::Training { len: report.len });
        writer.build_index(opts.seed).with_context(|| format!("training {factory} on {} vectors", report.len))?;
        report.trained = true;
    }
    Ok(report)
}

/// Adds precomputed global descriptors (row i describes `items[i]`; e.g. the `.npy` that
/// `vpr describe` writes with the same model, on this or other machines) to the index in `dir`,
/// creating it with `model` if it does not exist yet, as [`add_images`] does with images. The
/// rows must have the model's output dimension and be finite; the model cannot check that they
/// came from it, so the caller vouches for that. Resumable like [`add_images`]: rows whose item
/// is already committed are skipped. An index that keeps local features for re-ranking cannot
/// take rows without them.
pub fn add_descriptors(
    dir: &Path,
    model: Option<&Path>,
    items: &[Place],
    vectors: ndarray::ArrayView2<f32>,
    opts: &BuildOptions,
    mut progress: impl FnMut(BuildProgress),
) -> Result<BuildReport> {
    if vectors.nrows() != items.len() {
        bail!("{} descriptor rows for {} images", vectors.nrows(), items.len());
    }
    if opts.local_features.is_some() {
        bail!("precomputed descriptors carry no local features, so an index of them cannot re-rank; index the images instead");
    }
    // Checked before anything is created: a new index of the wrong model would be left behind.
    if let Some(m) = model {
        let (parsed, _) = artefact::read_model(m)?;
        if parsed.header.output_dim != vectors.ncols() {
            bail!("the descriptors have {} dimensions, but {} ({}) describes images with {}", vectors.ncols(), m.display(), parsed.header.pipeline, parsed.header.output_dim);
        }
    }
    let (mut writer, model, keep) = open_writer(dir, model, opts)?;
    if let Some(k) = keep {
        bail!("{}: this index keeps local features for {k}, which precomputed descriptors do not carry; add the images instead", dir.display());
    }
    let d = model.header.output_dim;
    if vectors.ncols() != d {
        bail!("the descriptors have {} dimensions, but the index's model ({}) describes images with {d}", vectors.ncols(), model.header.pipeline);
    }
    if let Some(r) = vectors.rows().into_iter().position(|r| r.iter().any(|v| !v.is_finite())) {
        bail!("descriptor row {r} ({}) is not finite", items[r].id);
    }
    let todo = fresh(&writer, items);
    let mut report = BuildReport { total: items.len(), already: items.len() - todo.len(), ..Default::default() };
    progress(BuildProgress::Start { total: items.len(), todo: todo.len() });
    for chunk in todo.chunks(opts.commit_every.max(1)) {
        let mut data = Vec::with_capacity(chunk.len() * d);
        for &i in chunk {
            data.extend(vectors.row(i).iter());
        }
        let rows = Array2::from_shape_vec((chunk.len(), d), data)?;
        let batch: Vec<Place> = chunk.iter().map(|&i| items[i].clone()).collect();
        let r = writer.add_with(rows.view(), &batch, None)?;
        report.added += r.added;
        report.already += r.skipped;
        for _ in chunk {
            progress(BuildProgress::Image);
        }
        progress(BuildProgress::Committed { len: writer.len() });
    }
    finish(&mut writer, opts, report, &mut progress)
}

/// An image's local features as the index keeps them: unit rows quantised to 8 bits with one
/// scale per feature (the format re-ranking matches).
pub fn store_features(f: &LocalFeatures) -> StoredFeatures {
    let mut desc = f.desc.clone();
    vpr_core::l2_normalize_rows(&mut desc);
    let q = vpr_verify::quantize_i8(desc.view(), vpr_verify::I8Scale::PerVector);
    StoredFeatures {
        xy: f.xy.iter().copied().collect(),
        scales: (0..q.codes.nrows()).map(|i| q.scale_of(i)).collect(),
        codes: q.codes.iter().copied().collect(),
    }
}
