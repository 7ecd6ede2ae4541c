//! `vpr bench`: every benchmark of vpr beside the reference a user would pick instead (FAISS,
//! numpy / scikit-learn, ONNX Runtime, OpenCV), run in one process so both sides see the same machine,
//! printed as tables with ratios. The Python sides are embedded scripts ([`scripts`]).

pub mod backbone;
pub mod crop;
pub mod kmeans_pca;
pub mod query;
pub mod scale;
pub mod scripts;
pub mod search;
pub mod verify;

use anyhow::Result;
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};

#[derive(Subcommand)]
pub enum BenchCmd {
    /// Backbone throughput at 640x480, batch 1 and 8, against bare ONNX Runtime.
    Backbone(backbone::BackboneArgs),
    /// Time per Lloyd iteration of the codebook k-means (1M x 40-D, k = 256) beside FAISS.
    Kmeans(KmeansArgs),
    /// PCA fit beside numpy / scikit-learn on the same matrices.
    Pca(PcaArgs),
    /// Index build time, bytes per vector, QPS and recall of exact and IVF-PQ search beside FAISS.
    Search(query::BenchSearchArgs),
    /// One photo from file to ranked places (decode, CNN, pooling, search), per stage.
    Query(query::BenchQueryArgs),
    /// Geometric verification (RANSAC fits, one match-and-verify, a 100-candidate re-rank) beside OpenCV.
    Verify(verify::BenchVerifyArgs),
    /// Peak memory and wall time of training, evaluating and indexing against database size.
    Scale(scale::ScaleArgs),
    /// Panorama -> perspective views beside py360convert: time and pixel differences.
    Crop(crop::BenchCropArgs),
}

#[derive(Args)]
pub struct KmeansArgs {
    /// Points clustered (synthetic, seeded).
    #[arg(long, default_value_t = 1_000_000)]
    points: usize,
    /// Dimension of the points.
    #[arg(long, default_value_t = 40)]
    dim: usize,
    /// Clusters (codebook words).
    #[arg(long, default_value_t = 256)]
    k: usize,
    /// Lloyd iterations, both sides.
    #[arg(long, default_value_t = 10)]
    iters: usize,
    /// Threads for both sides (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Skip the FAISS side.
    #[arg(long)]
    no_faiss: bool,
}

#[derive(Args)]
pub struct PcaArgs {
    /// Threads for both sides (0: one per core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Skip the numpy / scikit-learn side.
    #[arg(long)]
    no_baselines: bool,
    /// Which Python baselines to run, comma-separated: numpy (f64 covariance or Gram + eigh),
    /// sklearn-full (svd_solver='full'), sklearn-randomized (its defaults), sklearn-matched
    /// (randomized with the fewest power iterations that bring it within 1e-3 of the exact
    /// explained variance) (default: all four; the exact ones only where min(N, D) <= 10,000).
    #[arg(long, value_delimiter = ',', value_parser = ["numpy", "sklearn-full", "sklearn-randomized", "sklearn-matched"])]
    baselines: Vec<String>,
    /// Shapes as NxD:K, comma-separated (default 20000x1024:256,10000x10240:2048; the paper's
    /// SPVP is 10000x215040:2048).
    #[arg(long, value_delimiter = ',')]
    cases: Vec<String>,
    /// Python with numpy and scikit-learn.
    #[arg(long, default_value = "python3")]
    python: String,
    /// Latent factors of the generated matrices.
    #[arg(long, default_value_t = 512)]
    rank: usize,
    /// Factor i has strength (1 + i)^-DECAY (variance (1 + i)^-2 DECAY).
    #[arg(long, default_value_t = 0.6)]
    decay: f32,
    /// Isotropic noise, relative to a factor of strength 1.
    #[arg(long, default_value_t = 0.05)]
    noise: f32,
}

/// `NxD:K` -> a PCA case on the automatic route.
fn parse_pca_case(s: &str) -> Result<kmeans_pca::PcaCase> {
    let bad = || anyhow::anyhow!("bad PCA case {s:?}: expected NxD:K, e.g. 10000x10240:2048");
    let (shape, k) = s.trim().split_once(':').ok_or_else(bad)?;
    let (n, d) = shape.split_once('x').ok_or_else(bad)?;
    Ok(kmeans_pca::PcaCase {
        n: n.parse().map_err(|_| bad())?,
        dim: d.parse().map_err(|_| bad())?,
        n_components: k.parse().map_err(|_| bad())?,
        solver: vpr_linalg::pca::PcaSolver::Auto,
    })
}


pub fn run(home: &Path, cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Backbone(a) => backbone::backbone(home, a),
        BenchCmd::Search(a) => query::search(a),
        BenchCmd::Query(a) => query::query(home, a),
        BenchCmd::Scale(a) => scale::scale(a),
        BenchCmd::Verify(a) => verify::verify_bench(a),
        BenchCmd::Crop(a) => crop::crop_bench(a),
        BenchCmd::Kmeans(a) => {
            let cfg = kmeans_pca::KMeansBenchConfig {
                n_points: a.points,
                dim: a.dim,
                k: a.k,
                iters: a.iters,
                threads: a.threads,
                faiss: !a.no_faiss,
                ..Default::default()
            };
            println!("{}", kmeans_pca::kmeans_bench(&cfg)?);
            Ok(())
        }
        BenchCmd::Pca(a) => {
            let spectrum = kmeans_pca::Spectrum { rank: a.rank, decay: a.decay, noise: a.noise };
            let mut cfg = kmeans_pca::PcaBenchConfig { threads: a.threads, baselines: !a.no_baselines, python: a.python, spectrum, ..Default::default() };
            if !a.baselines.is_empty() {
                cfg.methods = a
                    .baselines
                    .iter()
                    .map(|m| match m.as_str() {
                        "sklearn-full" => "sklearn_full",
                        "sklearn-randomized" => "sklearn_rand",
                        "sklearn-matched" => "sklearn_rand_matched",
                        other => other,
                    })
                    .map(String::from)
                    .collect();
            }
            if !a.cases.is_empty() {
                cfg.cases = a.cases.iter().map(|c| parse_pca_case(c)).collect::<Result<_>>()?;
            }
            println!("{}", kmeans_pca::pca_bench(&cfg)?);
            Ok(())
        }
    }
}

/// /proc/loadavg's first three fields: other work on the machine skews both sides of a
/// comparison, so every benchmark prints it.
pub fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg").map(|l| l.split_whitespace().take(3).collect::<Vec<_>>().join(" ")).unwrap_or_else(|_| "unknown".into())
}

/// A file of the project's shared test data (`shared/data/<rel>` beside the working directory or
/// one of its ancestors, or under `$VPR_SHARED_DATA`), when it is there. Benchmarks use it for
/// real inputs (the Tokyo 24/7 image, Daejeon520 positions) and fall back to generated ones.
pub fn shared_data(rel: &str) -> Option<PathBuf> {
    if let Ok(root) = std::env::var("VPR_SHARED_DATA") {
        let p = Path::new(&root).join(rel);
        if p.exists() {
            return Some(p);
        }
    }
    let cwd = std::env::current_dir().ok()?;
    cwd.ancestors().map(|a| a.join("shared/data").join(rel)).find(|p| p.exists())
}
