//! `vpr index build|add|info`: an index directory from a trained model and database images.

use crate::inputs::{collect_images, is_image_list, progress, read_image_list};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use vpr_core::Place;
use vpr_dataset::Position;
use vpr_locate::{add_descriptors, add_images, BuildOptions, BuildProgress};

#[derive(Subcommand)]
pub enum IndexCmd {
    /// Describe database images with a model and index them (resumes an interrupted build).
    Build(BuildArgs),
    /// Append images to an existing index (described with the index's own model).
    Add(AddArgs),
    /// What an index holds: model, structure, size, positions, files.
    Info(InfoArgs),
    /// Merge every segment of an index into one (crash-safe; readers keep working). Builds merge
    /// automatically as they commit, so this is only needed to reach a single file.
    Compact(CompactArgs),
}

#[derive(Args)]
pub struct CompactArgs {
    /// Index directory.
    #[arg(long)]
    index: PathBuf,
}

/// Where the database images come from, and where they were taken.
#[derive(Args)]
pub struct Source {
    /// Images: folders (searched recursively), files, or a .txt list of paths.
    #[arg(long, num_args = 1.., required_unless_present_any = ["dataset", "descriptors"], conflicts_with_all = ["dataset", "descriptors"])]
    images: Vec<PathBuf>,
    /// Precomputed descriptors instead of images: the N x D float32 .npy that `vpr describe`
    /// writes with the index's model (e.g. on several machines, one share of the images each),
    /// its rows' image paths read from the .txt of the same name. Nothing is described again;
    /// the rows must come from the same model (their dimension is checked).
    #[arg(long, conflicts_with = "dataset")]
    descriptors: Option<PathBuf>,
    /// A dataset in any layout `vpr eval` reads (VPR-Bench, gt.csv, database.csv, @UTM@ names,
    /// Patch-NetVLAD .npz, Daejeon520, manifest.json): its database images are indexed with
    /// their positions.
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// CSV with a path column and lat/lon or UTM columns (optional heading/yaw) giving the
    /// positions of --images, matched by path relative to the CSV's folder or by file name.
    /// Without it, positions come from `@UTM_east@UTM_north@zone@band@lat@lon@` file names.
    #[arg(long, conflicts_with = "dataset")]
    positions: Option<PathBuf>,
}

#[derive(Args)]
pub struct BuildArgs {
    /// Trained model (`vpr train`); copied into the index.
    #[arg(long)]
    model: PathBuf,
    #[command(flatten)]
    source: Source,
    /// Index directory (created, or resumed if it holds an interrupted build of the same model).
    #[arg(long)]
    out: PathBuf,
    /// Search structure, FAISS-style: Flat, FlatF16, PQ32, IVF1024,PQ64, IVF4096,PQ32+R, OPQ32,IVF1024,PQ32+R.
    #[arg(long, default_value = "Flat")]
    factory: String,
    /// Keep every image's local features so queries can be re-ranked by geometric verification,
    /// e.g. `rerank(xfeat;k=100)` (recorded in the index; queries re-rank with it by default).
    #[arg(long)]
    rerank: Option<String>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Args)]
pub struct AddArgs {
    /// Index directory.
    #[arg(long)]
    index: PathBuf,
    #[command(flatten)]
    source: Source,
    /// Retrain the search structure (IVF/PQ) on all vectors after adding.
    #[arg(long)]
    retrain: bool,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Args)]
pub struct RunArgs {
    /// Images per committed segment (an interruption loses at most one segment's work).
    #[arg(long, default_value_t = 256)]
    commit_every: usize,
    /// Images per network call.
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// ONNX Runtime threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
    /// Seed of the search structure's training.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

#[derive(Args)]
pub struct InfoArgs {
    /// Index directory.
    #[arg(long)]
    index: PathBuf,
    /// Print as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(home: &Path, cmd: IndexCmd) -> Result<()> {
    match cmd {
        IndexCmd::Build(a) => {
            let images = db_images(&a.source)?;
            let mut opts = options(&a.run, a.factory, false);
            opts.local_features = a.rerank.as_deref().map(|r| r.parse().map_err(|e: String| anyhow::anyhow!("--rerank: {e}"))).transpose()?;
            build(home, &a.out, Some(&a.model), &images, a.source.descriptors.as_deref(), &opts)
        }
        IndexCmd::Add(a) => {
            let images = db_images(&a.source)?;
            let opts = options(&a.run, "Flat".into(), a.retrain);
            build(home, &a.index, None, &images, a.source.descriptors.as_deref(), &opts)
        }
        IndexCmd::Info(a) => info(&a.index, a.json),
        IndexCmd::Compact(a) => {
            let t = std::time::Instant::now();
            let mut w = vpr_index::IndexWriter::open(&a.index)?;
            let before = w.compact()?;
            tracing::info!("{}: {before} segment(s) merged into {} in {:.1} s", a.index.display(), w.meta().segments.len(), t.elapsed().as_secs_f64());
            Ok(())
        }
    }
}

fn options(r: &RunArgs, factory: String, retrain: bool) -> BuildOptions {
    let threads = r.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()));
    BuildOptions { factory, commit_every: r.commit_every, batch: r.batch, threads, seed: r.seed, train: true, retrain, local_features: None }
}

/// Indexes `images`: described here, or their rows of the `descriptors` .npy.
fn build(home: &Path, dir: &Path, model: Option<&Path>, images: &[Place], descriptors: Option<&Path>, opts: &BuildOptions) -> Result<()> {
    if images.is_empty() {
        bail!("no database images given");
    }
    let bar = progress(0, "indexing");
    let t = std::time::Instant::now();
    let on_progress = |p| match p {
        BuildProgress::Start { total, todo } => {
            bar.set_length(todo);
            if todo < total {
                tracing::info!("resuming: {} of {total} images are already in {}", total - todo, dir.display());
            }
        }
        BuildProgress::Image => bar.inc(1),
        BuildProgress::Committed { len } => bar.set_message(format!("{len} committed")),
        BuildProgress::Training { len } => tracing::info!("training the search structure on {len} vectors"),
    };
    let report = match descriptors {
        None => add_images(home, dir, model, images, opts, on_progress)?,
        Some(npy) => {
            let rows = read_descriptors(npy, images.len())?;
            add_descriptors(dir, model, images, rows.view(), opts, on_progress)?
        }
    };
    bar.finish_and_clear();
    for (path, why) in &report.failed {
        tracing::warn!("skipped {}: {why}", path.display());
    }
    tracing::info!(
        "{}: {} images ({} added, {} already there, {} failed) in {:.1} s{}",
        dir.display(),
        report.len,
        report.added,
        report.already,
        report.failed.len(),
        t.elapsed().as_secs_f64(),
        if report.trained { "; search structure trained" } else { "" }
    );
    if report.len == 0 {
        bail!("{}: no image could be indexed", dir.display());
    }
    Ok(())
}

/// The database images of a dataset in any layout `vpr eval` reads, with their positions and
/// absolute paths; ids are the paths as the dataset writes them.
pub fn dataset_images(ds_path: &Path) -> Result<Vec<Place>> {
    let ds = vpr_dataset::import(ds_path, None).with_context(|| format!("{}: cannot import dataset", ds_path.display()))?;
    let root = if ds_path.is_dir() { ds_path.to_path_buf() } else { ds_path.parent().unwrap_or(Path::new(".")).to_path_buf() };
    ds.db
        .iter()
        .map(|it| {
            let mut im = image_at(&root.join(&it.path), it.path.clone())?;
            set_position(&mut im, it.position.as_ref(), it.heading_deg.map(f64::from));
            Ok(im)
        })
        .collect()
}

/// The N x D rows of a descriptors .npy, checked against the `n` paths listed beside it.
fn read_descriptors(npy: &Path, n: usize) -> Result<ndarray::Array2<f32>> {
    let (shape, data) = vpr_data::npy::read::<f32>(npy).with_context(|| format!("{}: cannot read descriptors", npy.display()))?;
    let [rows, d] = shape[..] else { bail!("{}: descriptors must be a 2-D array (images x dimensions), not shape {shape:?}", npy.display()) };
    if rows != n {
        bail!("{}: {rows} descriptor rows, but {} lists {n} images", npy.display(), npy.with_extension("txt").display());
    }
    Ok(ndarray::Array2::from_shape_vec((rows, d), data)?)
}

/// The image paths of a descriptors .npy's rows: its .txt (one path per line, as `vpr describe`
/// writes them: relative ones are relative to the working directory); ids are the paths as written.
fn descriptor_rows(npy: &Path) -> Result<Vec<(PathBuf, String)>> {
    let list = npy.with_extension("txt");
    let text = std::fs::read_to_string(&list).with_context(|| format!("{}: cannot read the image list of {} (`vpr describe` writes it beside the .npy)", list.display(), npy.display()))?;
    Ok(text.lines().filter(|l| !l.trim().is_empty()).map(|l| (PathBuf::from(l), l.to_string())).collect())
}

/// The database images of a source, with absolute paths (the index outlives the working directory).
pub fn db_images(s: &Source) -> Result<Vec<Place>> {
    if let Some(ds_path) = &s.dataset {
        return dataset_images(ds_path);
    }
    // (file, id): a list's entries are identified as written; folder contents by their path
    // below the folder given.
    let files: Vec<(PathBuf, String)> = if let Some(npy) = &s.descriptors {
        descriptor_rows(npy)?
    } else if s.images.len() == 1 && is_image_list(&s.images[0]) {
        read_image_list(&s.images[0])?
    } else {
        let roots: Vec<PathBuf> = s.images.iter().map(|p| if p.is_dir() { p.clone() } else { p.parent().map(Path::to_path_buf).unwrap_or_default() }).collect();
        collect_images(&s.images)?
            .into_iter()
            .map(|f| {
                let root = roots.iter().find(|r| f.starts_with(r));
                let id = root.and_then(|r| f.strip_prefix(r).ok()).unwrap_or(&f).to_string_lossy().replace('\\', "/");
                (f, id)
            })
            .collect()
    };
    let positions = match &s.positions {
        Some(csv) => Some(read_positions(csv)?),
        None => None,
    };
    let mut out = Vec::with_capacity(files.len());
    for (f, id) in files {
        let mut im = image_at(&f, id)?;
        let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        match &positions {
            Some(p) => {
                let hit = p.get(&im.id).or_else(|| p.get(&name));
                if let Some((pos, yaw)) = hit {
                    set_position(&mut im, Some(pos), *yaw);
                }
            }
            None => {
                if let Ok(Some(it)) = vpr_dataset::import::at_names::parse_name(&name) {
                    set_position(&mut im, it.position.as_ref(), it.heading_deg.map(f64::from));
                }
            }
        }
        out.push(im);
    }
    Ok(out)
}

fn image_at(path: &Path, id: String) -> Result<Place> {
    // Absolute (the index outlives the working directory); a missing file keeps its given path
    // and gets its own error when read.
    let abs = match path.canonicalize() {
        Ok(p) => p,
        Err(_) => std::path::absolute(path).with_context(|| path.display().to_string())?,
    };
    Ok(Place::new(id, abs.to_string_lossy().into_owned()))
}

fn set_position(im: &mut Place, p: Option<&Position>, heading_deg: Option<f64>) {
    match p {
        Some(Position::Frame(f)) => im.frame = Some(*f),
        Some(p) => {
            if let Ok((lat, lon)) = p.to_latlon() {
                (im.lat, im.lon) = (Some(lat), Some(lon));
            }
        }
        None => {}
    }
    im.heading_deg = heading_deg;
}

/// Positions by path (relative to the CSV's folder) and by file name.
fn read_positions(csv: &Path) -> Result<HashMap<String, (Position, Option<f64>)>> {
    let items = vpr_dataset::import::position_csv::read_items(csv).with_context(|| csv.display().to_string())?;
    let mut map = HashMap::new();
    for it in items {
        let Some(p) = it.position else { continue };
        let yaw = it.heading_deg.map(f64::from);
        let name = it.path.rsplit('/').next().unwrap_or(&it.path).to_string();
        map.insert(name, (p, yaw));
        map.insert(it.path.clone(), (p, yaw));
    }
    Ok(map)
}

fn info(dir: &Path, json: bool) -> Result<()> {
    let r = vpr_index::IndexReader::open(dir)?;
    let model = vpr_locate::artefact::load(dir, &r.meta().model)?;
    let m = r.meta();
    let items = r.items();
    let geo = items.iter().filter(|i| i.lat.is_some()).count();
    let frames = items.iter().filter(|i| i.frame.is_some()).count();
    let headings = items.iter().filter(|i| i.heading_deg.is_some()).count();
    let bytes: u64 = std::fs::read_dir(dir)?.filter_map(|e| e.ok()?.metadata().ok()).map(|m| m.len()).sum();
    let lf_bytes: u64 = m.segments.iter().filter_map(|s| s.features.as_ref()).map(|f| f.bytes).sum();
    let (mut lat0, mut lat1, mut lon0, mut lon1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for i in items {
        if let (Some(a), Some(o)) = (i.lat, i.lon) {
            (lat0, lat1, lon0, lon1) = (lat0.min(a), lat1.max(a), lon0.min(o), lon1.max(o));
        }
    }
    let summary = serde_json::json!({
        "index": dir.display().to_string(),
        "format": format!("{} v{}", m.format, m.format_version),
        "images": items.len(),
        "dim": m.dim,
        "metric": m.metric.to_string(),
        "factory": m.factory,
        "storage": m.storage,
        "segments": m.segments.len(),
        "trained": m.trained.as_ref().map(|t| serde_json::json!({"covers": t.covers, "seed": t.seed, "file": t.file.file})),
        "model": {
            "pipeline": model.header.pipeline.to_string(),
            "output_dim": model.header.output_dim,
            "backbone": model.spec().backbone.name(),
            "sha256": m.model.sha256,
            "seed": model.header.seed,
        },
        "with_position": geo,
        "with_frame": frames,
        "with_heading": headings,
        "bounds": (geo > 0).then(|| serde_json::json!({"lat": [lat0, lat1], "lon": [lon0, lon1]})),
        "local_features": m.local_features.as_ref().map(|lf| serde_json::json!({
            "rerank": lf.spec,
            "dim": lf.dim,
            "bytes_per_image": lf_bytes / items.len().max(1) as u64,
        })),
        "bytes_on_disk": bytes,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
        return Ok(());
    }
    println!("index      {}", dir.display());
    println!("format     {} v{}, {} segments, all checksums verified", m.format, m.format_version, m.segments.len());
    println!("images     {} ({geo} with lat/lon, {frames} with a frame number, {headings} with a heading)", items.len());
    if geo > 0 {
        println!("area       lat {lat0:.6}..{lat1:.6}, lon {lon0:.6}..{lon1:.6}");
    }
    println!("model      {} -> {}-D ({}; sha256 {})", model.header.pipeline, model.header.output_dim, model.spec().backbone, m.model.sha256);
    let trained = match &m.trained {
        Some(t) => format!("trained on the first {} vectors (seed {})", t.covers, t.seed),
        None if vpr_locate::build::needs_training(&m.factory)? => "not trained yet (trained when opened)".into(),
        None => "exact scan, no training needed".into(),
    };
    println!("structure  {} ({}, {:?} storage), {trained}", m.factory, m.metric, m.storage);
    match &m.local_features {
        Some(lf) => println!(
            "features   {} ({}-D local features kept for re-ranking, {:.1} kB per image)",
            lf.spec,
            lf.dim,
            lf_bytes as f64 / 1e3 / items.len().max(1) as f64
        ),
        None => println!("features   none kept (queries cannot be re-ranked; build with --rerank to keep them)"),
    }
    println!("on disk    {:.1} MB", bytes as f64 / 1e6);
    Ok(())
}
