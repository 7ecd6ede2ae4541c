//! `vpr bench scale`: peak resident memory and wall time of training, evaluating and indexing
//! against database size (1k .. 259,040 images and beyond), each size in a fresh child process so
//! its peak (`VmHWM`) is its own.
//!
//! The images are not real files: local features are generated per image, deterministically from
//! the seed and the image number, by one of two documented sources —
//!
//! * `--features DIR` (a folder of `vpr features` .npz files, or a feature cache): real local
//!   features, reused cyclically; image `i` takes real set `i mod R` with every descriptor
//!   jittered by Gaussian noise (sigma 5 % of its norm) and every position shifted by up to one
//!   stride-16 cell (wrapped into the image), so no two images are identical;
//! * otherwise synthetic stride-16 maps: 1000 features of 112-D non-negative activations per
//!   640x640 image, drawn around 64 "visual word" centres, 16 of them per place (8 images share a
//!   place), positions on the 40x40 grid.
//!
//! Stages per size N: training the pipeline (at most `--train-images`, so memory must stop
//! growing past that), the evaluation run (`vpr eval`'s runner: train, describe the N database
//! images and 1000 queries, rank; descriptors held in memory), and building an index of the N
//! images on disk (streamed in commits, as `vpr index build`).

use anyhow::{bail, Context, Result};
use clap::Args;
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;
use vpr_core::memory::{human_bytes, peak_resident_bytes, Budget};
use vpr_core::LocalFeatures;
use vpr_pool::pipeline::PipelineSpec;
use vpr_pool::train::{FeatureSource, TrainConfig};

#[derive(Args, Clone)]
pub struct ScaleArgs {
    /// Database sizes, comma-separated.
    #[arg(long, default_value = "1000,4000,16000,64000,259040", value_delimiter = ',')]
    sizes: Vec<usize>,
    /// Pipelines, ';'-separated (preset names or pipeline strings).
    #[arg(long, default_value = "spvp;vlad")]
    pipelines: String,
    /// Training images at most (the memory must stop growing past it).
    #[arg(long, default_value_t = vpr_pool::train::DEFAULT_MAX_IMAGES)]
    train_images: usize,
    /// Queries of the evaluation stage.
    #[arg(long, default_value_t = 1000)]
    queries: usize,
    /// Real local features to reuse (a folder of .npz files); default: synthetic maps.
    #[arg(long)]
    features: Option<PathBuf>,
    /// Stages to run: train, eval, index (comma-separated).
    #[arg(long, default_value = "train,eval,index", value_delimiter = ',')]
    stages: Vec<String>,
    /// Write the table (markdown), the JSON rows and the plot here.
    #[arg(long, default_value = "bench-scale")]
    out: PathBuf,
    /// Seed of the synthetic feature maps and of training.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Internal: run one (pipeline, size, stage) in this process and print a JSON line.
    #[arg(long, hide = true)]
    one: Option<String>,
}

/// Local features of image `i`, generated on demand.
pub struct Generated {
    n: usize,
    seed: u64,
    real: Vec<LocalFeatures>,
}

impl Generated {
    pub fn new(n: usize, seed: u64, features: Option<&Path>) -> Result<Generated> {
        let mut real = Vec::new();
        if let Some(dir) = features {
            let mut files: Vec<PathBuf> = walk(dir)?.into_iter().filter(|p| p.extension().is_some_and(|e| e == "npz")).collect();
            files.sort();
            files.truncate(4096);
            for f in files {
                if let Some(lf) = std::fs::read(&f).ok().and_then(|b| vpr_data::features::from_npz_bytes(&b)) {
                    real.push(lf);
                }
            }
            if real.is_empty() {
                bail!("{}: no local-feature .npz files", dir.display());
            }
        }
        Ok(Generated { n, seed, real })
    }

    fn synthetic(&self, i: usize) -> LocalFeatures {
        let (d, words, n) = (112usize, 64usize, 1000usize);
        let centre = |w: usize, k: usize| -> f32 {
            let mut r = ChaCha8Rng::seed_from_u64(self.seed ^ 0xc3a5 ^ ((w * 131 + k) as u64));
            r.random::<f32>() * 3.0
        };
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let mut place = ChaCha8Rng::seed_from_u64(self.seed ^ 0x51ac ^ (i / 8) as u64);
        let mine: Vec<usize> = (0..16).map(|_| place.random_range(0..words)).collect();
        let mut desc = Array2::<f32>::zeros((n, d));
        let mut xy = Array2::<f32>::zeros((n, 2));
        for r in 0..n {
            let w = mine[rng.random_range(0..mine.len())];
            for k in 0..d {
                desc[[r, k]] = (centre(w, k) + rng.random::<f32>() * 0.6 - 0.3).clamp(0.0, 6.0);
            }
            let cell = rng.random_range(0..1600usize);
            xy[[r, 0]] = (cell % 40) as f32 * 16.0 + 8.0;
            xy[[r, 1]] = (cell / 40) as f32 * 16.0 + 8.0;
        }
        let score: Vec<f32> = (0..n).map(|r| 1.0 - r as f32 / n as f32).collect();
        LocalFeatures { desc, xy, scale: vec![16.0; n], score, image_size: (640, 640) }
    }

    fn jittered(&self, i: usize) -> LocalFeatures {
        let base = &self.real[i % self.real.len()];
        if i < self.real.len() {
            return base.clone();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        let mut f = base.clone();
        for mut row in f.desc.rows_mut() {
            let norm = row.dot(&row).sqrt().max(1e-6);
            let sigma = norm * 0.05 / (row.len() as f32).sqrt();
            row.iter_mut().for_each(|v| *v += sigma * vpr_linalg::random::gaussian(&mut rng));
        }
        let (w, h) = (f.image_size.0 as f32, f.image_size.1 as f32);
        let (dx, dy) = (rng.random_range(-16.0f32..16.0), rng.random_range(-16.0f32..16.0));
        for mut p in f.xy.rows_mut() {
            p[0] = (p[0] + dx).rem_euclid(w);
            p[1] = (p[1] + dy).rem_euclid(h);
        }
        f
    }
}

impl FeatureSource for Generated {
    fn len(&self) -> usize {
        self.n
    }
    fn get(&self, i: usize) -> Result<LocalFeatures> {
        Ok(if self.real.is_empty() { self.synthetic(i) } else { self.jittered(i) })
    }
}

fn walk(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| d.display().to_string())? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    Ok(out)
}

/// One measured (pipeline, size, stage).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Row {
    pub pipeline: String,
    pub n: usize,
    pub stage: String,
    pub seconds: f64,
    pub peak_bytes: u64,
    pub detail: String,
}

/// Runs one stage in this process.
fn run_one(a: &ScaleArgs, pipeline: &str, n: usize, stage: &str) -> Result<Row> {
    let spec: PipelineSpec = pipeline.parse()?;
    let src = Generated::new(n, a.seed, a.features.as_deref())?;
    let cfg = TrainConfig { seed: a.seed, max_images: a.train_images, memory: Budget::new(None), ..TrainConfig::default() };
    let t = Instant::now();
    let detail = match stage {
        "train" => {
            let m = vpr_pool::train::train(&spec, &src, "synthetic", &cfg, Default::default(), &|_| {})?;
            format!("{} training images -> {}-D", m.header.training.images_used, m.header.output_dim)
        }
        "eval" => {
            let q = Generated { n: a.queries.min(n), seed: a.seed ^ 0x9e37, real: src.real.clone() };
            let rc = vpr_eval::methods::RunConfig { train: cfg, top_n: 50, factory: "Flat".into(), batch: 256 };
            let out = vpr_eval::methods::run(&spec, &src, Some(&q), "synthetic", &rc, None, &|_| {})?;
            format!("{} db + {} queries described at {}-D, ranked", out.db.nrows(), out.query_descriptors().nrows(), out.model.output_dim)
        }
        "index" => {
            let m = vpr_pool::train::train(&spec, &src, "synthetic", &cfg, Default::default(), &|_| {})?;
            let t_index = Instant::now();
            let dir = tempfile::Builder::new().prefix("vpr-bench-scale-").tempdir()?;
            let rec = vpr_index::ModelRecord { record: serde_json::json!({"pipeline": pipeline}), sha256: "synthetic".into() };
            let mut w = vpr_index::IndexWriter::open_or_create(dir.path(), "Flat", vpr_index::Metric::InnerProduct, m.header.output_dim, rec)?;
            let ids: Vec<usize> = (0..n).collect();
            for chunk in ids.chunks(4096) {
                use rayon::prelude::*;
                let feats: Vec<LocalFeatures> = chunk.par_iter().map(|&i| src.get(i)).collect::<Result<_>>()?;
                let v = m.describe_batch(&feats)?;
                let items: Vec<vpr_core::Place> = chunk.iter().map(|i| vpr_core::Place::new(format!("img{i}"), format!("img{i}.jpg"))).collect();
                w.add(v.view(), &items)?;
            }
            let segs = w.meta().segments.len();
            drop(w);
            let r = vpr_index::IndexReader::open(dir.path())?;
            let idx = r.index(1)?;
            let q = m.describe_batch(&[src.get(0)?])?;
            let hits = idx.search_hits(q.as_slice().expect("contiguous"), 5, vpr_index::SearchParams::new(1))?;
            if hits[0].first().map(|h| h.id) != Some(0) {
                bail!("image 0 does not find itself in the index");
            }
            let bytes: u64 = std::fs::read_dir(dir.path())?.filter_map(|e| e.ok()?.metadata().ok()).map(|m| m.len()).sum();
            format!("index of {n} x {}-D in {segs} segments, {} on disk, {:.1} s after training", m.header.output_dim, human_bytes(bytes), t_index.elapsed().as_secs_f64())
        }
        other => bail!("unknown stage {other:?} (train, eval, index)"),
    };
    Ok(Row { pipeline: pipeline.into(), n, stage: stage.into(), seconds: t.elapsed().as_secs_f64(), peak_bytes: peak_resident_bytes().unwrap_or(0), detail })
}

pub fn scale(a: ScaleArgs) -> Result<()> {
    if let Some(one) = &a.one {
        let mut it = one.splitn(3, '@');
        let (Some(n), Some(stage), Some(p)) = (it.next(), it.next(), it.next()) else { bail!("--one N@STAGE@PIPELINE") };
        let row = run_one(&a, p, n.parse()?, stage)?;
        println!("{}", serde_json::to_string(&row)?);
        return Ok(());
    }
    std::fs::create_dir_all(&a.out)?;
    let exe = std::env::current_exe()?;
    let pipelines: Vec<String> = a.pipelines.split(';').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect();
    let source = match &a.features {
        Some(d) => format!("real local features of {} reused with jitter (descriptor noise 5 %, shift <= 16 px)", d.display()),
        None => "synthetic stride-16 maps (1000 x 112-D features per 640x640 image, 8 images per place)".into(),
    };
    println!("vpr bench scale: {source}; training on at most {} images; each run in its own process", a.train_images);
    println!("{:<58} {:>8} {:>6} {:>9} {:>10}  detail", "pipeline", "N", "stage", "seconds", "peak RSS");
    let mut rows: Vec<Row> = Vec::new();
    for p in &pipelines {
        for &n in &a.sizes {
            for stage in &a.stages {
                let mut cmd = std::process::Command::new(&exe);
                cmd.args(["bench", "scale", "--one", &format!("{n}@{stage}@{p}"), "--train-images", &a.train_images.to_string()])
                    .args(["--queries", &a.queries.to_string(), "--seed", &a.seed.to_string()]);
                if let Some(f) = &a.features {
                    cmd.arg("--features").arg(f);
                }
                let o = cmd.output().context("running a child process")?;
                let line = String::from_utf8_lossy(&o.stdout).lines().rev().find(|l| l.starts_with('{')).map(str::to_string);
                let row = match line.and_then(|l| serde_json::from_str::<Row>(&l).ok()) {
                    Some(r) if o.status.success() => r,
                    _ => {
                        let err = String::from_utf8_lossy(&o.stderr).lines().rev().take(2).collect::<Vec<_>>().join(" | ");
                        Row { pipeline: p.clone(), n, stage: stage.clone(), seconds: f64::NAN, peak_bytes: 0, detail: format!("FAILED ({}): {err}", o.status) }
                    }
                };
                println!("{:<58} {:>8} {:>6} {:>9.1} {:>10}  {}", clip(&row.pipeline), row.n, row.stage, row.seconds, human_bytes(row.peak_bytes), row.detail);
                rows.push(row);
                std::fs::write(a.out.join("scale.json"), serde_json::to_vec_pretty(&rows)?)?;
            }
        }
    }
    plot(&a.out, &rows)?;
    println!("table rows and plot: {}", a.out.display());
    Ok(())
}

fn clip(s: &str) -> String {
    if s.len() > 58 {
        format!("{}...", &s[..55])
    } else {
        s.to_string()
    }
}

fn plot(out: &Path, rows: &[Row]) -> Result<()> {
    use vpr_plot::chart::{nice_ticks, style, LineChart, Series};
    let mut keys: Vec<(String, String)> = rows.iter().map(|r| (r.pipeline.clone(), r.stage.clone())).collect();
    keys.dedup();
    keys.sort();
    keys.dedup();
    let series: Vec<Series> = keys
        .iter()
        .enumerate()
        .map(|(i, (p, s))| {
            let (color, dashed) = style(i);
            Series {
                label: format!("{s}: {p}"),
                color,
                dashed,
                points: rows.iter().filter(|r| &r.pipeline == p && &r.stage == s && r.peak_bytes > 0).map(|r| ((r.n as f64).log10(), r.peak_bytes as f64 / 1e9)).collect(),
            }
        })
        .collect();
    let ymax = rows.iter().map(|r| r.peak_bytes as f64 / 1e9).fold(1.0, f64::max) * 1.1;
    let (x0, x1) = rows.iter().map(|r| (r.n as f64).log10()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    let chart = LineChart {
        title: "Peak resident memory against database size".into(),
        x_label: "log10(database images)".into(),
        y_label: "peak RSS (GB)".into(),
        x_range: (x0.floor(), x1.ceil()),
        y_range: (0.0, ymax),
        x_ticks: nice_ticks(x0.floor(), x1.ceil(), 5),
        y_ticks: nice_ticks(0.0, ymax, 6),
        y_percent: false,
        series,
        markers: true,
    };
    chart.render().save(&out.join("scale_memory"))?;
    Ok(())
}
