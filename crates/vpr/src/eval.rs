//! `vpr eval`: several pooling pipelines side by side on one dataset, per backbone, on local
//! features extracted once (and cached on disk, so another run with other pooling settings never
//! runs the CNN), scored with vpr-eval and written as a report folder.

use crate::inputs::progress;
use anyhow::{bail, Context, Result};
use clap::Args;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use vpr_backbone::local::{extract_batch, prepare, ExtractConfig, LocalFeatures, Mode};
use vpr_backbone::{Backbone, Head, Kind, SessionOptions};
use vpr_eval::cache::{Entry, ExtractKey, FeatureCache};
use vpr_eval::import::{self, Format};
use vpr_eval::methods::{self, RunConfig, Stage};
use vpr_eval::report::{self, figures, files, ExtractionSummary, FailedMethod, InputSummary, MethodReport, RunReport};
use vpr_eval::subset::{self, Reason};
use vpr_eval::{Dataset, TruthSource};
use vpr_pool::model::TrainConfig;
use vpr_pool::pipeline::PipelineSpec;

#[derive(Args)]
pub struct EvalArgs {
    /// Dataset folder (or manifest .json / Patch-NetVLAD .npz / VPR-Bench .npy); the layout is
    /// detected unless --format is given.
    #[arg(long, conflicts_with_all = ["db", "queries"])]
    dataset: Option<PathBuf>,
    /// Database folder (with --queries instead of --dataset).
    #[arg(long, requires = "queries")]
    db: Option<PathBuf>,
    /// Query folder (with --db).
    #[arg(long, requires = "db")]
    queries: Option<PathBuf>,
    /// Layout: manifest, daejeon520, vprbench, gt-csv, position-csv, patchnetvlad, at-names,
    /// sequence[:TOLERANCE] (with --db/--queries: sequence[:TOLERANCE] or at-names).
    #[arg(long)]
    format: Option<String>,
    /// Backbones whose local features are evaluated (comma-separated).
    #[arg(long, default_value = "effnet-lite0")]
    backbones: String,
    /// Pipelines, comma-separated: preset names (spvp, vlad, gem, spoc, mac, rmac, mop,
    /// netvlad-soft, bow) or full pipeline strings; the backbone part is replaced by each backbone.
    #[arg(long, default_value = "spvp,vlad,netvlad-soft,mop,bow,gem,spoc,mac,rmac")]
    pipelines: String,
    /// Distance thresholds D in metres (geographic datasets).
    #[arg(long, default_value = "10,20,25,30,40,50")]
    thresholds: String,
    /// D sweep of frame-index datasets, in steps between database frames.
    #[arg(long, default_value = "0,1,2,3,5,10")]
    frame_tolerances: String,
    /// Ground truth: auto (the dataset's own lists where it has them), coordinates, annotations.
    #[arg(long, default_value = "auto")]
    truth: String,
    /// Report folder.
    #[arg(long)]
    out: PathBuf,
    /// Local-feature cache (default: a `cache` folder beside the report folder).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Seed of every random choice (sampling, k-means++, PCA).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long)]
    threads: Option<usize>,
    #[arg(long, default_value_t = 8)]
    batch: usize,
    /// Longer image side before the network.
    #[arg(long, default_value_t = 640)]
    max_side: u32,
    /// Scale images whose longer side is smaller up to this many pixels first (tiny thumbnails).
    #[arg(long)]
    upscale_to: Option<u32>,
    /// Keep every K-th database image and query (by index), for a documented subset.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Results kept per query (recall and precision curves go to this N).
    #[arg(long, default_value_t = 50)]
    top_n: usize,
    /// Search structure used to rank (vpr-index factory string). `Flat` is exact; e.g. `PQ16` or
    /// `IVF16,PQ32+R` measure the recall lost to compression on the same descriptors.
    #[arg(long, default_value = "Flat")]
    index_factory: String,
    /// Local features sampled for codebooks.
    #[arg(long, default_value_t = 10_000_000)]
    codebook_samples: usize,
    #[arg(long, default_value_t = 25)]
    kmeans_iters: usize,
    /// Queries shown in each qualitative grid.
    #[arg(long, default_value_t = 8)]
    grid_queries: usize,
}

fn parse_list(s: &str, what: &str) -> Result<Vec<f64>> {
    s.split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| t.parse::<f64>().ok().filter(|v| v.is_finite() && *v >= 0.0).with_context(|| format!("{what}: '{t}' is not a non-negative number")))
        .collect()
}

/// Split on commas outside parentheses: `spvp(1,2,4;k=256),gem` -> [`spvp(1,2,4;k=256)`, `gem`].
fn split_pipelines(s: &str) -> Vec<String> {
    let (mut out, mut cur, mut depth) = (Vec::new(), String::new(), 0i32);
    for c in s.chars() {
        match c {
            '(' => depth += 1,
            ')' => depth -= 1,
            ',' if depth == 0 => {
                out.push(std::mem::take(&mut cur));
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    out.push(cur);
    out.into_iter().map(|p| p.trim().to_string()).filter(|p| !p.is_empty()).collect()
}

fn parse_format(s: &str) -> Result<Format> {
    let (name, arg) = s.split_once(':').map_or((s, None), |(a, b)| (a, Some(b)));
    let tol = || -> Result<u32> { arg.map_or(Ok(0), |a| a.parse().with_context(|| format!("--format {s}: bad tolerance"))) };
    Ok(match name {
        "manifest" => Format::Manifest,
        "daejeon520" => Format::Daejeon520,
        "vprbench" => Format::VprBench,
        "gt-csv" | "correspondence" => Format::CorrespondenceCsv,
        "position-csv" => Format::PositionCsv,
        "patchnetvlad" => Format::PatchNetVlad(Default::default()),
        "at-names" => Format::AtFilenames,
        "sequence" => Format::Sequence { tolerance: tol()? },
        other => bail!("unknown --format {other:?} (manifest, daejeon520, vprbench, gt-csv, position-csv, patchnetvlad, at-names, sequence[:TOL])"),
    })
}

/// The dataset, the folder its paths are relative to, and the layout name.
fn load_dataset(a: &EvalArgs) -> Result<(Dataset, PathBuf, String)> {
    if let Some(p) = &a.dataset {
        let fmt = a.format.as_deref().map(parse_format).transpose()?;
        let fmt = match fmt {
            Some(f) => f,
            None => import::detect(p)?,
        };
        let ds = import::import(p, Some(fmt.clone())).with_context(|| format!("{}: cannot import the dataset", p.display()))?;
        let root = if p.is_file() {
            p.parent().map(Path::to_path_buf).unwrap_or_else(|| ".".into())
        } else {
            p.clone()
        };
        // Patch-NetVLAD and VPR-Bench files name images relative to their own folders.
        return Ok((ds, root, format!("{fmt:?}")));
    }
    let (Some(db), Some(q)) = (&a.db, &a.queries) else { bail!("give --dataset DIR, or --db DIR and --queries DIR") };
    let (db, q) = (std::fs::canonicalize(db).with_context(|| db.display().to_string())?, std::fs::canonicalize(q).with_context(|| q.display().to_string())?);
    let root: PathBuf = db.ancestors().find(|r| q.starts_with(r)).map(Path::to_path_buf).unwrap_or_else(|| "/".into());
    let rel = |p: &Path| p.strip_prefix(&root).map(|r| r.to_string_lossy().replace('\\', "/")).unwrap_or_default();
    let fmt = a.format.as_deref().map(parse_format).transpose()?.unwrap_or(Format::Sequence { tolerance: 0 });
    let ds = match &fmt {
        Format::Sequence { tolerance } => vpr_eval::import::sequence::import(&root, &rel(&db), &rel(&q), *tolerance)?,
        Format::AtFilenames => vpr_eval::import::at_names::import_folders(&root, &rel(&db), &rel(&q))?,
        other => bail!("--db/--queries take --format sequence[:TOL] or at-names, not {other:?}"),
    };
    ds.validate()?;
    Ok((ds, root, format!("{fmt:?}")))
}

/// Extraction of one backbone in one mode, through the cache.
struct Extracted {
    /// Per image of the list: features, an error message, or None (not attempted: missing).
    results: Vec<Option<std::result::Result<LocalFeatures, String>>>,
    summary: ExtractionSummary,
    weights_sha256: String,
}

#[allow(clippy::too_many_arguments)]
fn extract_cached(
    home: &Path,
    kind: Kind,
    mode: Mode,
    top_k: Option<usize>,
    paths: &[Option<PathBuf>],
    cache_root: &Path,
    a: &EvalArgs,
) -> Result<Extracted> {
    let t0 = Instant::now();
    let wpath = vpr_backbone::store::weights_path(home, kind.name());
    let wbytes = std::fs::read(&wpath).with_context(|| format!("{}: weights missing (run `vpr models fetch`)", wpath.display()))?;
    let weights_sha256 = vpr_backbone::store::sha256_hex(&wbytes);
    drop(wbytes);
    let mode_name = if mode == Mode::Sparse { "sparse" } else { "dense" };
    let key = ExtractKey {
        backbone: kind.name().into(),
        weights_sha256: weights_sha256.clone(),
        mode: mode_name.into(),
        max_side: a.max_side,
        upscale_to: a.upscale_to,
        top_k,
    };
    let cache = FeatureCache::new(cache_root, &key);
    let mut results: Vec<Option<std::result::Result<LocalFeatures, String>>> = vec![None; paths.len()];
    let mut todo: Vec<(usize, PathBuf, String)> = Vec::new();
    let (mut from_cache, mut extracted) = (0usize, 0usize);
    for (i, p) in paths.iter().enumerate() {
        let Some(p) = p else { continue };
        match cache.key(p) {
            Err(e) => results[i] = Some(Err(format!("{}: {e}", p.display()))),
            Ok(k) => match cache.load(&k) {
                Some(Entry::Features(f)) => {
                    results[i] = Some(Ok(f));
                    from_cache += 1;
                }
                Some(Entry::Failed(m)) => {
                    results[i] = Some(Err(m));
                    from_cache += 1;
                }
                None => todo.push((i, p.clone(), k)),
            },
        }
    }
    let loaded = !todo.is_empty();
    if loaded {
        let mut opts = SessionOptions::default();
        if let Some(t) = a.threads {
            opts.threads = t;
        }
        let mut net = Backbone::load(home, kind, Head::LocalFeatures, opts)?;
        let cfg = ExtractConfig { top_k: top_k.unwrap_or(usize::MAX), max_side: a.max_side, mode, normalize: false };
        let bar = progress(todo.len(), &format!("{} {mode_name} features", kind.name()));
        for chunk in todo.chunks(a.batch.max(1)) {
            // Decode and resize in parallel; the network then runs per group of equal size.
            let prepared: Vec<std::result::Result<vpr_backbone::local::Prepared, String>> = chunk
                .par_iter()
                .map(|(_, p, _)| {
                    let img = vpr_data::load_rgb(p, vpr_data::ImageLimits::default()).map_err(|e| e.to_string())?;
                    let img = match a.upscale_to {
                        Some(u) if img.width().max(img.height()) < u => {
                            let s = u as f64 / img.width().max(img.height()) as f64;
                            let (w, h) = (((img.width() as f64 * s).round() as u32).max(1), ((img.height() as f64 * s).round() as u32).max(1));
                            image::imageops::resize(&img, w, h, image::imageops::FilterType::CatmullRom)
                        }
                        _ => img,
                    };
                    Ok(prepare(&img, a.max_side))
                })
                .collect();
            let mut dims: Vec<_> = prepared.iter().filter_map(|p| p.as_ref().ok().map(|p| p.tensor.dim())).collect();
            dims.sort();
            dims.dedup();
            for dim in dims {
                let group: Vec<usize> = (0..chunk.len()).filter(|&j| prepared[j].as_ref().is_ok_and(|p| p.tensor.dim() == dim)).collect();
                let refs: Vec<&vpr_backbone::local::Prepared> = group.iter().map(|&j| prepared[j].as_ref().unwrap()).collect();
                let feats = extract_batch(&mut net, &refs, cfg)?;
                for (&j, f) in group.iter().zip(feats) {
                    let (i, _, k) = &chunk[j];
                    if let Err(e) = cache.store(k, &f) {
                        bar.suspend(|| eprintln!("warning: cannot write the feature cache ({e}); going on without it"));
                    }
                    results[*i] = Some(Ok(f));
                    extracted += 1;
                }
            }
            for (j, p) in prepared.iter().enumerate() {
                if let Err(e) = p {
                    let (i, _, k) = &chunk[j];
                    // Decoding failures are cached too: a second run needs no network for them.
                    let _ = cache.store_failure(k, e);
                    results[*i] = Some(Err(e.clone()));
                }
            }
            bar.inc(chunk.len() as u64);
        }
        bar.finish_and_clear();
    }
    let ok: Vec<&LocalFeatures> = results.iter().flatten().filter_map(|r| r.as_ref().ok()).collect();
    let failed = results.iter().flatten().filter(|r| r.is_err()).count();
    let summary = ExtractionSummary {
        backbone: kind.name().into(),
        mode: mode_name.into(),
        top_k,
        max_side: a.max_side,
        upscale_to: a.upscale_to,
        images: paths.iter().flatten().count(),
        extracted,
        from_cache,
        failed,
        backbone_loaded: loaded,
        seconds: t0.elapsed().as_secs_f64(),
        mean_features_per_image: ok.iter().map(|f| f.len()).sum::<usize>() as f64 / ok.len().max(1) as f64,
    };
    Ok(Extracted { results, summary, weights_sha256 })
}

/// A pipeline string, or a preset name with an optional codebook size: `vlad(k=16)`,
/// `spvp(1,2;k=64)` (the preset's other defaults kept).
fn parse_pipeline(arg: &str) -> Result<PipelineSpec> {
    if arg.contains('|') || !arg.contains("k=") {
        return Ok(arg.parse()?);
    }
    let (open, close) = (arg.find('('), arg.rfind(')'));
    let (Some(open), Some(close)) = (open, close) else { bail!("expected name(...;k=N)") };
    let mut k = None;
    let mut rest = Vec::new();
    for part in arg[open + 1..close].split(';').flat_map(|p| p.split(',')).map(str::trim) {
        match part.strip_prefix("k=") {
            Some(v) => k = Some(v.parse::<usize>().with_context(|| format!("bad codebook size {v:?}"))?),
            None if !part.is_empty() => rest.push(part),
            None => {}
        }
    }
    let name = &arg[..open];
    let bare = if rest.is_empty() { name.to_string() } else { format!("{name}({})", rest.join(",")) };
    let mut spec: PipelineSpec = bare.parse()?;
    if !spec.needs_codebook() {
        bail!("{name} has no codebook; k= does not apply");
    }
    spec.k = k.expect("found above");
    if spec.k < 2 {
        bail!("a codebook needs k >= 2 words");
    }
    Ok(spec)
}

/// Short label of a pipeline argument: a preset name as given, else its pooling and reduction.
fn label_of(arg: &str) -> String {
    match arg.split_once('|') {
        None => arg.trim().to_string(),
        Some((_, rest)) => rest.split('|').map(str::trim).collect::<Vec<_>>().join(" | "),
    }
}

pub fn run(home: &Path, a: EvalArgs) -> Result<()> {
    if let Some(t) = a.threads {
        // Only the first configuration of the global pool counts; later calls are harmless.
        let _ = rayon::ThreadPoolBuilder::new().num_threads(t).build_global();
    }
    let thresholds = parse_list(&a.thresholds, "--thresholds")?;
    let frame_tolerances = parse_list(&a.frame_tolerances, "--frame-tolerances")?;
    let truth = match a.truth.as_str() {
        "auto" => TruthSource::Auto,
        "coordinates" => TruthSource::Coordinates,
        "annotations" => TruthSource::Annotations,
        o => bail!("--truth {o:?}: auto, coordinates or annotations"),
    };
    let kinds: Vec<Kind> = a.backbones.split(',').map(str::trim).filter(|s| !s.is_empty()).map(Kind::parse).collect::<Result<_>>()?;
    let pipe_args = split_pipelines(&a.pipelines);
    if kinds.is_empty() || pipe_args.is_empty() {
        bail!("need at least one backbone and one pipeline");
    }
    let specs: Vec<(String, PipelineSpec)> = pipe_args
        .iter()
        .map(|p| Ok((label_of(p), parse_pipeline(p).with_context(|| format!("--pipelines: {p}"))?)))
        .collect::<Result<_>>()?;
    let (full, root, format) = load_dataset(&a)?;
    std::fs::create_dir_all(a.out.join("figures")).with_context(|| format!("{}: cannot create the report folder", a.out.display()))?;
    let cache_root = a.cache.clone().unwrap_or_else(|| a.out.parent().unwrap_or(Path::new(".")).join("cache"));
    let mut notes = Vec::new();

    // A documented subset: every K-th image of both sets (kept as a full dataset, not an exclusion).
    let ds = if a.stride > 1 {
        notes.push(format!(
            "subset: every {}th database image and query (by index) of {} / {} — --stride {}",
            a.stride,
            full.db.len(),
            full.queries.len(),
            a.stride
        ));
        subset::subset(&full, |i| (i % a.stride != 0).then_some(Reason::Missing), |i| (i % a.stride != 0).then_some(Reason::Missing)).dataset
    } else {
        full
    };
    eprintln!("{}: {} database images, {} queries ({format})", ds.name, ds.db.len(), ds.queries.len());

    // Inputs: which files exist; positions where the truth needs them.
    let n_db = ds.db.len();
    let all_items: Vec<&vpr_eval::Item> = ds.db.iter().chain(&ds.queries).collect();
    let paths: Vec<Option<PathBuf>> = all_items.iter().map(|it| Some(root.join(&it.path)).filter(|p| p.is_file())).collect();
    let score_cfg = report::ScoreConfig { thresholds: thresholds.clone(), frame_tolerances, truth, max_n: a.top_n, ..Default::default() };
    let sweep_ts = report::score::sweep_thresholds(&ds, &score_cfg).0;
    let needs_pos = subset::needs_positions(&ds, &sweep_ts, truth);

    // Local features, once per backbone and mode (cached).
    let mut extraction = Vec::new();
    let mut features: BTreeMap<(&'static str, bool), Extracted> = BTreeMap::new();
    for &k in &kinds {
        let own: Vec<PipelineSpec> = specs.iter().map(|(_, s)| methods::for_backbone(s, k.name())).collect();
        for mode in [Mode::Dense, Mode::Sparse] {
            if !own.iter().any(|s| methods::mode_of(s) == mode) {
                continue;
            }
            let top_k = methods::extraction_for(&own, mode);
            let ex = extract_cached(home, k, mode, top_k, &paths, &cache_root, &a)?;
            eprintln!(
                "{} {}: {} images, {} extracted, {} from cache, {} failed, {:.1} features/image, {:.1} s{}",
                k.name(),
                ex.summary.mode,
                ex.summary.images,
                ex.summary.extracted,
                ex.summary.from_cache,
                ex.summary.failed,
                ex.summary.mean_features_per_image,
                ex.summary.seconds,
                if ex.summary.backbone_loaded { "" } else { " (network not loaded)" }
            );
            extraction.push(ex.summary.clone());
            features.insert((k.name(), mode == Mode::Sparse), ex);
        }
    }

    // Exclusions: the same for every method, so all are scored on the same queries.
    let reason = |i: usize| -> Option<Reason> {
        if paths[i].is_none() {
            return Some(Reason::Missing);
        }
        if let Some(err) = features.values().find_map(|e| e.results[i].as_ref().and_then(|r| r.as_ref().err())) {
            return Some(Reason::Unreadable(err.clone()));
        }
        if needs_pos && all_items[i].position.is_none() {
            return Some(Reason::NoPosition);
        }
        None
    };
    let sub = subset::subset(&ds, reason, |q| reason(n_db + q));
    let counts = |ex: &[subset::Excluded]| subset::counts(ex).into_iter().map(|(k, v)| (k.to_string(), v)).collect::<BTreeMap<_, _>>();
    let input = InputSummary {
        db_listed: ds.db.len(),
        queries_listed: ds.queries.len(),
        db_used: sub.dataset.db.len(),
        queries_used: sub.dataset.queries.len(),
        excluded_db: sub.excluded_db.clone(),
        excluded_queries: sub.excluded_queries.clone(),
        excluded_db_counts: counts(&sub.excluded_db),
        excluded_query_counts: counts(&sub.excluded_queries),
    };
    for (set, list) in [("database", &sub.excluded_db), ("query", &sub.excluded_queries)] {
        for e in list.iter() {
            let detail = if let Reason::Unreadable(m) = &e.reason { format!(": {m}") } else { String::new() };
            eprintln!("excluded {set} image {} ({}{detail})", e.path, e.reason.key());
        }
    }
    if sub.dataset.db.is_empty() || sub.dataset.queries.is_empty() {
        bail!("nothing to evaluate: {} usable database images, {} usable queries", sub.dataset.db.len(), sub.dataset.queries.len());
    }
    let geo = vpr_eval::position_error::is_geographic(&sub.dataset);
    if !geo {
        notes.push("positions are frame indices (or absent), not metres: the position estimate (vpr_geo::estimate_position) is skipped; the top-1 error is in frames".into());
    }
    if kinds.contains(&Kind::Xfeat) && specs.iter().any(|(_, s)| s.layer == vpr_pool::pipeline::Layer::S16) {
        notes.push("pipelines naming the s16 layer run on XFeat keypoints (kp) for the xfeat backbone".into());
    }
    let sds = &sub.dataset;
    files::write_lists(&a.out, sds)?;

    let mut methods_out: Vec<MethodReport> = Vec::new();
    let mut failed: Vec<FailedMethod> = Vec::new();
    let mut rankings: Vec<Vec<Vec<(usize, f32)>>> = Vec::new();
    let run_cfg = RunConfig {
        train: TrainConfig {
            seed: a.seed,
            max_side: a.max_side,
            max_codebook_features: a.codebook_samples,
            kmeans_iters: a.kmeans_iters,
            ..Default::default()
        },
        top_n: a.top_n,
        factory: a.index_factory.clone(),
    };
    for &k in &kinds {
        for (label, spec) in &specs {
            let spec = methods::for_backbone(spec, k.name());
            let ex = &features[&(k.name(), methods::mode_of(&spec) == Mode::Sparse)];
            let take = |i: usize| ex.results[i].as_ref().and_then(|r| r.as_ref().ok()).cloned().expect("usable item has features");
            let db_f: Vec<LocalFeatures> = sub.db_map.iter().map(|&i| take(i)).collect();
            let q_f: Vec<LocalFeatures> = sub.query_map.iter().map(|&q| take(n_db + q)).collect();
            let bar = progress(db_f.len() + q_f.len(), &format!("{} {label}", k.name()));
            let on = |s: Stage| match s {
                Stage::Training(t) => bar.set_message(t.to_string()),
                Stage::KMeans(i, n) => bar.set_message(format!("k-means {i}/{n}")),
                Stage::Described(n) => {
                    bar.set_message("describing");
                    bar.inc(n as u64)
                }
                Stage::Searching => bar.set_message("searching"),
            };
            let out = methods::run(&spec, &db_f, &q_f, &ex.weights_sha256, &run_cfg, &on);
            bar.finish_and_clear();
            let out = match out {
                Ok(o) => o,
                Err(e) => {
                    eprintln!("{} {label}: failed: {e:#}", k.name());
                    failed.push(FailedMethod { backbone: k.name().into(), pipeline: spec.to_string(), error: format!("{e:#}") });
                    continue;
                }
            };
            let scores = report::score(sds, &out.ranking, &score_cfg)?;
            let t = &out.model.header.training;
            let mut mnotes = Vec::new();
            if t.reduction_dim_used < t.reduction_dim_requested {
                mnotes.push(format!("PCA to {} requested, {} training vectors allow {}", t.reduction_dim_requested, t.reduction_samples, t.reduction_dim_used));
            }
            let dir = format!("methods/{}__{}", k.name(), report::slug(label));
            files::write_method(&a.out.join(&dir), sds, &out.ranking, &scores.positives, &out.db, &out.queries)?;
            let e = &scores.main;
            eprintln!(
                "{:<13} {:<24} R@1 {:5.1}  R@5 {:5.1}  R@10 {:5.1}  R@20 {:5.1}  ({}-D, {:.1} s)",
                k.name(),
                label,
                100.0 * e.recall_at(1),
                100.0 * e.recall_at(5),
                100.0 * e.recall_at(10),
                100.0 * e.recall_at(20),
                out.model.header.output_dim,
                out.train_seconds + out.describe_seconds + out.search_seconds
            );
            methods_out.push(MethodReport {
                backbone: k.name().into(),
                pipeline: spec.to_string(),
                label: label.clone(),
                dir,
                descriptor_dim: out.model.header.output_dim,
                train_seconds: out.train_seconds,
                describe_seconds: out.describe_seconds,
                search_seconds: out.search_seconds,
                notes: mnotes,
                scores,
            });
            rankings.push(out.ranking);
        }
    }

    let mut rep = RunReport {
        tool: format!("vpr {} eval", env!("CARGO_PKG_VERSION")),
        dataset: sds.name.clone(),
        dataset_path: a.dataset.as_ref().unwrap_or(&root).display().to_string(),
        format,
        seed: a.seed,
        unit: if geo { "m".into() } else { "frames".into() },
        main_truth: methods_out.first().map_or("n/a".into(), |m| m.scores.main.describe()),
        sweep_thresholds: sweep_ts,
        input,
        counting: report::COUNTING.iter().map(|s| s.to_string()).collect(),
        precision_definition: report::PRECISION_DEFINITION.into(),
        extraction,
        methods: methods_out,
        failed_methods: failed,
        notes,
        figures: Vec::new(),
    };
    // Figures: the same grid queries for every method.
    let mut figs = Vec::new();
    if let Some(m) = rep.methods.first() {
        let has: Vec<bool> = m.scores.positives.iter().map(|p| !p.is_empty()).collect();
        let grid_q = figures::pick_grid_queries(&has, a.grid_queries, a.seed);
        for k in &kinds {
            figs.extend(figures::backbone_charts(&a.out, &rep, k.name())?);
        }
        for (m, r) in rep.methods.iter().zip(&rankings) {
            figs.extend(figures::method_figures(&a.out, &rep, sds, &root, m, r, &grid_q)?);
        }
    }
    rep.figures = figs.iter().flat_map(|f| [format!("{f}.png"), format!("{f}.svg")]).collect();
    report::write_json(&a.out, &rep)?;
    report::tables::write(&a.out, &rep)?;
    let m0 = rep.methods.first();
    eprintln!(
        "summary: database {} used of {} (excluded {:?}), queries {} used of {} (excluded {:?}); at {}: {} evaluated, {} without positives (excluded from the rates)",
        rep.input.db_used,
        rep.input.db_listed,
        rep.input.excluded_db_counts,
        rep.input.queries_used,
        rep.input.queries_listed,
        rep.input.excluded_query_counts,
        rep.main_truth,
        m0.map_or(0, |m| m.scores.main.evaluated),
        m0.map_or(0, |m| m.scores.main.without_positives),
    );
    if !rep.failed_methods.is_empty() {
        eprintln!("{} method(s) failed (listed in the report)", rep.failed_methods.len());
    }
    eprintln!("report: {}", a.out.join("report.md").display());
    if rep.methods.is_empty() {
        bail!("every method failed");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn pipelines_split_outside_parentheses() {
        assert_eq!(super::split_pipelines("spvp(1,2,4;k=256), gem,vlad(k=16)"), vec!["spvp(1,2,4;k=256)", "gem", "vlad(k=16)"]);
        assert_eq!(super::label_of("effnet-lite0/s16/top1000/pca40 | vlad(k=16) | none"), "vlad(k=16) | none");
        let v = super::parse_pipeline("vlad(k=16)").unwrap();
        assert_eq!(v.to_string(), "effnet-lite0/s16/top1000/pca40 | vlad(k=16) | pca-w(2048)");
        let s = super::parse_pipeline("spvp(1,2;k=32)").unwrap();
        assert_eq!(s.to_string(), "effnet-lite0/s16/top1000/pca40 | spvp(1,2;k=32) | pca-w(2048)");
        assert!(super::parse_pipeline("gem(k=3)").is_err());
    }
}
