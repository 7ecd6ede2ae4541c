//! `vpr train` and `vpr describe`: a folder of images to a trained pipeline (one model file), and
//! images to descriptors with that model.

use crate::inputs::{collect_images, is_image_list, progress, read_image_list};
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use vpr_backbone::local::LocalFeatures;
use vpr_backbone::{Backbone, Head, Kind, SessionOptions};
use vpr_pool::model::{self, Model, TrainConfig, TrainingSummary};
use vpr_pool::pipeline::PipelineSpec;

#[derive(Args)]
pub struct TrainArgs {
    /// Training images: a folder (searched recursively) or a text file listing one path per line.
    #[arg(long)]
    images: PathBuf,
    /// The pipeline, e.g. `effnet-lite0/s16/top1000/pca40 | spvp(1,2,4;k=256) | pca-w(2048)`, or a
    /// bare method name (spvp, vlad, netvlad-soft, mop, bow, gem, spoc, mac, rmac) for its defaults.
    #[arg(long, default_value = "spvp")]
    pipeline: String,
    /// Output model file.
    #[arg(long)]
    out: PathBuf,
    /// Seed of every random choice (sampling, k-means++, randomised PCA); recorded in the model.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Use at most this many images (a seeded sample).
    #[arg(long)]
    max_images: Option<usize>,
    /// Local features sampled for the codebook (the paper: 10M).
    #[arg(long, default_value_t = 10_000_000)]
    codebook_samples: usize,
    /// Lloyd iterations of the codebook k-means.
    #[arg(long, default_value_t = 25)]
    kmeans_iters: usize,
    /// Longer image side before the network.
    #[arg(long, default_value_t = 640)]
    max_side: u32,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    #[arg(long)]
    threads: Option<usize>,
}

#[derive(Args)]
pub struct DescribeArgs {
    /// The model file written by `vpr train`.
    #[arg(long)]
    model: PathBuf,
    /// Images or folders.
    #[arg(required = true)]
    images: Vec<PathBuf>,
    /// Output .npy (N x D float32); the image of each row is listed in the same name with .txt.
    #[arg(long)]
    out: PathBuf,
    /// Refuse unless the model was trained on this backbone.
    #[arg(long)]
    backbone: Option<String>,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    #[arg(long)]
    threads: Option<usize>,
}

fn list_images(p: &Path) -> Result<Vec<PathBuf>> {
    if p.is_file() && is_image_list(p) {
        return Ok(read_image_list(p)?.into_iter().map(|(f, _)| f).collect());
    }
    collect_images(&[p.to_path_buf()])
}

/// Seeded sample of `n` items (all of them, in order, when n >= len).
fn sample<T: Clone>(items: &[T], n: usize, seed: u64) -> Vec<T> {
    if n >= items.len() {
        return items.to_vec();
    }
    // A seeded Fisher-Yates on indices (splitmix64), then back to input order.
    let mut idx: Vec<usize> = (0..items.len()).collect();
    let mut s = seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
    for i in (1..idx.len()).rev() {
        s = s.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = s;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        idx.swap(i, (z % (i as u64 + 1)) as usize);
    }
    let mut keep = idx[..n].to_vec();
    keep.sort();
    keep.into_iter().map(|i| items[i].clone()).collect()
}

fn options(threads: Option<usize>) -> SessionOptions {
    let mut o = SessionOptions::default();
    if let Some(t) = threads {
        o.threads = t;
    }
    o
}

/// Extract local features of `paths`, reporting and skipping unreadable images.
pub fn extract_all(
    net: &mut Backbone,
    paths: &[PathBuf],
    cfg: vpr_backbone::local::ExtractConfig,
    batch: usize,
    what: &str,
) -> Result<Vec<(usize, LocalFeatures)>> {
    let bar = progress(paths.len(), what);
    let mut out = Vec::with_capacity(paths.len());
    vpr_backbone::pipeline::extract_images(net, paths, cfg, batch, Default::default(), |i, r| {
        match r {
            Ok(f) => out.push((i, f)),
            Err(e) => bar.suspend(|| eprintln!("skipped: {e}")),
        }
        bar.inc(1);
        Ok(())
    })?;
    bar.finish_and_clear();
    Ok(out)
}

pub fn train(home: &Path, a: TrainArgs) -> Result<()> {
    let spec: PipelineSpec = a.pipeline.parse()?;
    let kind = Kind::parse(&spec.backbone)?;
    let listed = list_images(&a.images)?;
    if listed.is_empty() {
        bail!("{}: no images", a.images.display());
    }
    let paths = sample(&listed, a.max_images.unwrap_or(usize::MAX), a.seed);
    eprintln!("training {spec}\n  on {} of {} images, seed {}", paths.len(), listed.len(), a.seed);
    let mut net = Backbone::load(home, kind, Head::LocalFeatures, options(a.threads))?;
    let feats: Vec<LocalFeatures> =
        extract_all(&mut net, &paths, model::extract_config(&spec, a.max_side), a.batch, "local features")?.into_iter().map(|(_, f)| f).collect();
    let summary = TrainingSummary {
        images_listed: listed.len(),
        images_used: feats.len(),
        images_skipped: paths.len() - feats.len(),
        ..Default::default()
    };
    let cfg = TrainConfig { seed: a.seed, max_side: a.max_side, max_codebook_features: a.codebook_samples, kmeans_iters: a.kmeans_iters, ..Default::default() };
    let bar = indicatif::ProgressBar::new(cfg.kmeans_iters as u64);
    bar.set_style(indicatif::ProgressStyle::with_template("k-means [{bar:30}] {pos}/{len} {per_sec} ETA {eta} {msg}").unwrap());
    let m = model::train(
        &spec,
        &feats,
        &net.weights_sha256,
        &cfg,
        summary,
        |stage| bar.suspend(|| eprintln!("  {stage}")),
        |it| {
            bar.set_position(it.iteration as u64 + 1);
            bar.set_message(format!("inertia {:.4}", it.inertia));
        },
    )?;
    bar.finish_and_clear();
    m.save(&a.out)?;
    let size = std::fs::metadata(&a.out)?.len();
    let t = &m.header.training;
    eprintln!(
        "model {} ({:.1} MB): {} -> {}-D descriptors; {} images, {} local features, trained in {:.1} s",
        a.out.display(),
        size as f64 / 1e6,
        m.header.pipeline,
        m.header.output_dim,
        t.images_used,
        t.local_features,
        t.seconds
    );
    if t.reduction_dim_used < t.reduction_dim_requested {
        eprintln!(
            "  note: PCA to {} was requested but {} training vectors allow only {} components",
            t.reduction_dim_requested, t.reduction_samples, t.reduction_dim_used
        );
    }
    Ok(())
}

pub fn describe(home: &Path, a: DescribeArgs) -> Result<()> {
    let m = Model::load(&a.model)?;
    let spec = &m.header.spec;
    if let Some(b) = &a.backbone {
        if Kind::parse(b)?.name() != spec.backbone {
            bail!("{}: the model was trained on {} features, not {b}", a.model.display(), spec.backbone);
        }
    }
    let kind = Kind::parse(&spec.backbone)?;
    let mut net = Backbone::load(home, kind, Head::LocalFeatures, options(a.threads))?;
    m.check_backbone(kind.name(), &net.weights_sha256).with_context(|| a.model.display().to_string())?;
    let paths = collect_images(&a.images)?;
    let feats = extract_all(&mut net, &paths, m.extract_config(), a.batch, "describe")?;
    let d = m.header.output_dim;
    let mut data = Vec::with_capacity(feats.len() * d);
    let mut names = Vec::with_capacity(feats.len());
    for (i, f) in &feats {
        let v = m.describe(f).with_context(|| paths[*i].display().to_string())?;
        data.extend_from_slice(&v);
        names.push(paths[*i].display().to_string());
    }
    vpr_data::npy::write(&a.out, &[feats.len(), d], &data)?;
    let list = a.out.with_extension("txt");
    vpr_data::write_atomic(&list, (names.join("\n") + "\n").as_bytes())?;
    eprintln!("{} descriptors of {d} dimensions -> {} (rows listed in {})", feats.len(), a.out.display(), list.display());
    if feats.is_empty() {
        bail!("no image could be described");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn seeded_sample() {
        let v: Vec<u32> = (0..100).collect();
        let a = super::sample(&v, 10, 1);
        assert_eq!(a.len(), 10);
        assert_eq!(a, super::sample(&v, 10, 1));
        assert_ne!(a, super::sample(&v, 10, 2));
        assert!(a.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(super::sample(&v, 200, 1), v);
    }
}
