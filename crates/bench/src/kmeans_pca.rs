//! Benchmarks of the codebook and PCA training against the usual Python
//! baselines, as library code behind `vpr bench kmeans` and `vpr bench pca`.
//!
//! * [`kmeans_bench`]: Lloyd iterations of [`Codebook`] training on a
//!   deterministic, structured, L2-normalised point set (1M x 40-D, like DELF
//!   descriptors after PCA) beside `faiss.Kmeans` on the same points
//!   (`scripts/faiss_kmeans.py`).
//! * [`pca_bench`]: [`Pca::fit_with`] beside numpy (covariance / Gram matrix +
//!   `eigh`) and scikit-learn (`svd_solver='full'` and `'randomized'`) on the
//!   same matrices (`scripts/numpy_pca.py`), with a check that the top
//!   eigenvalues agree.
//!
//! Both return a printable table. The Python side is optional: when
//! `python3`, numpy, FAISS or scikit-learn is missing the table says so
//! instead of failing. The Python scripts run with `OPENBLAS_CORETYPE` and
//! `OPENBLAS_L2_SIZE` removed from their environment (they can slow
//! OpenBLAS down on this kind of machine) and with their thread count set
//! to the benchmark's.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use crate::load_average;
use anyhow::{anyhow, Context, Result};
use ndarray::{Array2, ArrayView2, Axis};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use vpr_linalg::kmeans::{kmeans_plus_plus, Codebook, KMeansConfig};
use vpr_linalg::par_matmul;
use vpr_linalg::pca::{auto_route, Pca, PcaConfig, PcaSolver};

/// Environment variables removed from the Python subprocesses.
const BLAS_ENV_REMOVED: [&str; 2] = ["OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"];

/// Path of an embedded Python script (written to a temporary folder).
fn script(name: &str) -> PathBuf {
    crate::scripts::path(name).unwrap_or_else(|_| PathBuf::from(name))
}

fn resolve_threads(threads: usize) -> usize {
    if threads > 0 {
        threads
    } else {
        std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
    }
}

fn thread_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("building the benchmark thread pool")
}


// ---------------------------------------------------------------------------
// Deterministic data.

/// Standard normal pair via Box–Muller.
fn gaussian_pair(rng: &mut ChaCha8Rng) -> (f32, f32) {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    let r = (-2.0 * u1.ln()).sqrt();
    let t = std::f64::consts::TAU * u2;
    ((r * t.cos()) as f32, (r * t.sin()) as f32)
}

fn fill_gaussian(rng: &mut ChaCha8Rng, out: &mut [f32]) {
    let mut it = out.chunks_exact_mut(2);
    for pair in &mut it {
        let (a, b) = gaussian_pair(rng);
        pair[0] = a;
        pair[1] = b;
    }
    if let [last] = it.into_remainder() {
        *last = gaussian_pair(rng).0;
    }
}

/// Rows generated per RNG stream: the data do not depend on the thread count.
const GEN_ROWS: usize = 16_384;

/// An `n x d` matrix of i.i.d. standard normals, deterministic for `seed`
/// (rows are generated in parallel, one ChaCha stream per block of rows).
fn gaussian_matrix(n: usize, d: usize, seed: u64) -> Array2<f32> {
    let mut out = Array2::<f32>::zeros((n, d));
    out.axis_chunks_iter_mut(Axis(0), GEN_ROWS)
        .into_par_iter()
        .enumerate()
        .for_each(|(b, mut blk)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(b as u64 + 1);
            let s = blk.as_slice_mut().expect("fresh array is contiguous");
            fill_gaussian(&mut rng, s);
        });
    out
}

fn l2_normalize_rows_inplace(x: &mut Array2<f32>) {
    x.axis_iter_mut(Axis(0)).into_par_iter().for_each(|mut r| {
        let n = r.dot(&r).sqrt();
        if n > 0.0 {
            r.mapv_inplace(|v| v / n);
        }
    });
}

/// Clustered, L2-normalised points like local descriptors: `clusters`
/// random unit centres, each point a uniformly chosen centre plus isotropic
/// Gaussian noise of standard deviation `noise` per dimension, then
/// normalised to unit length. Deterministic for `seed` (independent of the
/// thread count).
pub fn clustered_points(n: usize, d: usize, clusters: usize, noise: f32, seed: u64) -> Array2<f32> {
    let clusters = clusters.max(1);
    let mut centres = {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut c = Array2::<f32>::zeros((clusters, d));
        fill_gaussian(&mut rng, c.as_slice_mut().expect("contiguous"));
        c
    };
    l2_normalize_rows_inplace(&mut centres);
    let mut x = gaussian_matrix(n, d, seed ^ 0x9E37_79B9_7F4A_7C15);
    x.axis_chunks_iter_mut(Axis(0), GEN_ROWS)
        .into_par_iter()
        .enumerate()
        .for_each(|(b, mut blk)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5851_F42D_4C95_7F2D);
            rng.set_stream(b as u64 + 1);
            for mut r in blk.rows_mut() {
                let c = centres.row(rng.random_range(0..clusters));
                r.iter_mut().zip(c.iter()).for_each(|(v, &ci)| *v = ci + noise * *v);
            }
        });
    l2_normalize_rows_inplace(&mut x);
    x
}

/// A matrix with a decaying spectrum like PCA inputs (VLADs, CNN
/// activations): `rank` latent factors of strength `(1 + i)^-decay` (variance
/// `(1 + i)^-2 decay`) along random directions, plus isotropic noise of
/// relative strength `noise`, rows L2-normalised. Deterministic for `seed`.
pub fn low_rank_matrix(n: usize, d: usize, spectrum: &Spectrum, seed: u64) -> Result<Array2<f32>> {
    let rank = spectrum.rank.clamp(1, d.max(1));
    let mut z = gaussian_matrix(n, rank, seed ^ 0x1);
    for mut r in z.rows_mut() {
        r.iter_mut().enumerate().for_each(|(i, v)| *v *= (1.0 + i as f32).powf(-spectrum.decay));
    }
    let w = gaussian_matrix(rank, d, seed ^ 0x2) / (d as f32).sqrt();
    let mut x = par_matmul(z.view(), w.view()).map_err(|e| anyhow!("generating the PCA matrix: {e}"))?;
    drop(z);
    let noise = gaussian_matrix(n, d, seed ^ 0x3);
    let scale = spectrum.noise / (d as f32).sqrt();
    x.axis_chunks_iter_mut(Axis(0), GEN_ROWS)
        .into_par_iter()
        .zip(noise.axis_chunks_iter(Axis(0), GEN_ROWS).into_par_iter())
        .for_each(|(mut a, b)| a.zip_mut_with(&b, |v, &g| *v += scale * g));
    drop(noise);
    l2_normalize_rows_inplace(&mut x);
    Ok(x)
}

fn write_npy(path: &Path, x: ArrayView2<f32>) -> Result<()> {
    let data: Vec<f32> = x.iter().copied().collect();
    vpr_data::npy::write(path, &[x.nrows(), x.ncols()], &data).with_context(|| format!("writing {}", path.display()))
}

// ---------------------------------------------------------------------------
// Python side.

/// What became of a Python baseline run.
enum PyOutcome {
    /// The script ran and printed `{"ok": true, ...}`.
    Ok(serde_json::Value),
    /// It could not run (no python, missing package, failure): why.
    Unavailable(String),
}

fn run_python(python: &str, script: &Path, args: &[String], threads: usize) -> PyOutcome {
    if !script.is_file() {
        return PyOutcome::Unavailable(format!("script {} not found", script.display()));
    }
    let mut cmd = Command::new(python);
    cmd.arg(script).args(args);
    for v in BLAS_ENV_REMOVED {
        cmd.env_remove(v);
    }
    let t = threads.to_string();
    for v in ["OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"] {
        cmd.env(v, &t);
    }
    let out = match cmd.output() {
        Ok(o) => o,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return PyOutcome::Unavailable(format!("`{python}` not found"));
        }
        Err(e) => return PyOutcome::Unavailable(format!("cannot run `{python}`: {e}")),
    };
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let last_line = stdout.lines().rev().find(|l| l.trim_start().starts_with('{'));
    let parsed = last_line.and_then(|l| serde_json::from_str::<serde_json::Value>(l).ok());
    match parsed {
        Some(v) if v["ok"].as_bool() == Some(true) && out.status.success() => PyOutcome::Ok(v),
        Some(v) if v["ok"].as_bool() == Some(false) => {
            PyOutcome::Unavailable(v["error"].as_str().unwrap_or("baseline unavailable").to_string())
        }
        _ => {
            let tail: String = stderr.lines().rev().take(3).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join(" | ");
            PyOutcome::Unavailable(format!("`{python} {}` failed ({}): {tail}", script.display(), out.status))
        }
    }
}

// ---------------------------------------------------------------------------
// Tables.

struct Table {
    header: Vec<String>,
    rows: Vec<Vec<String>>,
    /// Leading columns that are left-aligned (the rest are right-aligned).
    left: usize,
}

impl Table {
    fn new(header: &[&str]) -> Self {
        Self { header: header.iter().map(|s| s.to_string()).collect(), rows: Vec::new(), left: 1 }
    }

    fn row(&mut self, cells: Vec<String>) {
        self.rows.push(cells);
    }

    fn render(&self) -> String {
        let ncol = self.header.len();
        let mut w: Vec<usize> = self.header.iter().map(|h| h.chars().count()).collect();
        for r in &self.rows {
            for (i, c) in r.iter().enumerate().take(ncol) {
                w[i] = w[i].max(c.chars().count());
            }
        }
        let line = |cells: &[String]| -> String {
            let mut s = String::new();
            for (i, c) in cells.iter().enumerate().take(ncol) {
                let pad = w[i] - c.chars().count();
                if i < self.left {
                    if i > 0 {
                        s.push_str("  ");
                    }
                    s.push_str(c);
                    s.push_str(&" ".repeat(pad));
                } else {
                    s.push_str("  ");
                    s.push_str(&" ".repeat(pad));
                    s.push_str(c);
                }
            }
            s.trim_end().to_string()
        };
        let mut out = line(&self.header);
        out.push('\n');
        out.push_str(&"-".repeat(w.iter().sum::<usize>() + 2 * (ncol - 1)));
        out.push('\n');
        for r in &self.rows {
            out.push_str(&line(r));
            out.push('\n');
        }
        out
    }
}

fn fmt_s(s: f64) -> String {
    if !s.is_finite() {
        "-".into()
    } else if s >= 100.0 {
        format!("{s:.1}")
    } else if s >= 1.0 {
        format!("{s:.3}")
    } else {
        format!("{s:.4}")
    }
}

fn fmt_ratio(r: Option<f64>) -> String {
    match r {
        Some(r) if r.is_finite() => format!("{r:.2}x"),
        _ => "-".into(),
    }
}

// ---------------------------------------------------------------------------
// k-means.

/// Parameters of [`kmeans_bench`].
#[derive(Debug, Clone, PartialEq)]
pub struct KMeansBenchConfig {
    /// Points (default 1 000 000).
    pub n_points: usize,
    /// Dimension (default 40, DELF after PCA).
    pub dim: usize,
    /// Codebook size (default 256).
    pub k: usize,
    /// Gaussian clusters the points are drawn from (default 1000).
    pub clusters: usize,
    /// Per-dimension noise standard deviation around the unit cluster
    /// centres, before normalisation (default 0.05).
    pub noise: f32,
    /// Lloyd iterations run by both implementations (default 10). vpr runs
    /// with a negative tolerance so it does not stop early; it only stops
    /// before `iters` if no point changes word.
    pub iters: usize,
    /// Threads for both sides; 0 = one per core (default 0).
    pub threads: usize,
    /// Seed of the data and of both trainings (default 0).
    pub seed: u64,
    /// vpr's k-means++ subset size ([`KMeansConfig::init_max_points`],
    /// default 65 536).
    pub init_max_points: usize,
    /// Python interpreter (default `python3`).
    pub python: String,
    /// Run the FAISS baseline (default true).
    pub faiss: bool,
}

impl Default for KMeansBenchConfig {
    fn default() -> Self {
        Self {
            n_points: 1_000_000,
            dim: 40,
            k: 256,
            clusters: 1000,
            noise: 0.05,
            iters: 10,
            threads: 0,
            seed: 0,
            init_max_points: KMeansConfig::default().init_max_points,
            python: "python3".into(),
            faiss: true,
        }
    }
}

/// Benchmarks vpr's k-means (time per Lloyd iteration, final inertia)
/// against `faiss.Kmeans` on the same points and returns a printable table.
///
/// vpr's k-means++ seeding is timed separately and not included in the
/// per-iteration time; FAISS seeds by random sampling (negligible). Both
/// inertias are measured by the assignment step of the last iteration,
/// divided by the number of points. vpr's iterations after the first prune
/// points that provably keep their word (Hamerly bounds), so its first
/// iteration (a full K-way search, like every FAISS iteration) is reported
/// on its own row too.
pub fn kmeans_bench(cfg: &KMeansBenchConfig) -> Result<String> {
    let threads = resolve_threads(cfg.threads);
    let pool = thread_pool(threads)?;
    let (n, d, k) = (cfg.n_points, cfg.dim, cfg.k);
    if k == 0 || n < k || d == 0 || cfg.iters == 0 {
        return Err(anyhow!("kmeans bench needs k >= 1, n >= k, dim >= 1 and iters >= 1 (n={n}, d={d}, k={k}, iters={})", cfg.iters));
    }
    let load_before = load_average();

    let t = Instant::now();
    let data = pool.install(|| clustered_points(n, d, cfg.clusters, cfg.noise, cfg.seed));
    let gen_s = t.elapsed().as_secs_f64();

    // vpr: seeding, then exactly `iters` Lloyd iterations.
    let kcfg = KMeansConfig {
        max_iters: cfg.iters,
        tol: f64::NEG_INFINITY,
        seed: cfg.seed,
        init_max_points: cfg.init_max_points,
        ..KMeansConfig::default()
    };
    let (init_s, iter_times, inertias, searched) = pool.install(|| -> Result<_> {
        let t0 = Instant::now();
        let init = kmeans_plus_plus(data.view(), k, kcfg.init_max_points, kcfg.seed)?;
        let init_s = t0.elapsed().as_secs_f64();
        let mut times = Vec::new();
        let mut searched = Vec::new();
        let mut last = Instant::now();
        let (_cb, log) = Codebook::refine(data.view(), Codebook::new(init)?, &kcfg, |r| {
            let now = Instant::now();
            times.push((now - last).as_secs_f64());
            searched.push(r.searched);
            last = now;
        })?;
        Ok((init_s, times, log, searched))
    })?;
    let vpr_iters = iter_times.len();
    let vpr_per_iter = iter_times.iter().sum::<f64>() / vpr_iters as f64;
    let vpr_first = iter_times[0];
    let vpr_inertia = inertias.last().copied().unwrap_or(f64::NAN) / n as f64;
    let searched_frac = searched.iter().map(|&s| s as f64).sum::<f64>() / (searched.len() * n) as f64;

    // FAISS on the same points.
    let faiss = if cfg.faiss {
        let dir = tempfile::tempdir().context("creating a temporary directory")?;
        let npy = dir.path().join("kmeans_points.npy");
        write_npy(&npy, data.view())?;
        drop(data);
        let args = vec![
            npy.display().to_string(),
            k.to_string(),
            cfg.iters.to_string(),
            threads.to_string(),
            cfg.seed.to_string(),
        ];
        run_python(&cfg.python, &script("faiss_kmeans.py"), &args, threads)
    } else {
        PyOutcome::Unavailable("not requested".into())
    };

    let mut table = Table::new(&["implementation", "points", "dim", "k", "threads", "iters", "s/iteration", "inertia/point", "vs FAISS"]);
    let (faiss_per_iter, faiss_first) = match &faiss {
        PyOutcome::Ok(v) => (v["s_per_iter"].as_f64(), v["first_iter_s"].as_f64()),
        PyOutcome::Unavailable(_) => (None, None),
    };
    let common = |label: String, iters: usize| vec![label, n.to_string(), d.to_string(), k.to_string(), threads.to_string(), iters.to_string()];
    let mut r = common("vpr (mean of all iterations)".into(), vpr_iters);
    r.extend([fmt_s(vpr_per_iter), format!("{vpr_inertia:.6}"), fmt_ratio(faiss_per_iter.map(|f| vpr_per_iter / f))]);
    table.row(r);
    let mut r = common("vpr iteration 0 (full search)".into(), 1);
    r.extend([fmt_s(vpr_first), "".into(), fmt_ratio(faiss_first.map(|f| vpr_first / f))]);
    table.row(r);
    let mut notes = Vec::new();
    match &faiss {
        PyOutcome::Ok(v) => {
            let it = v["niter"].as_u64().unwrap_or(0) as usize;
            let mut r = common(format!("FAISS {} (mean)", v["faiss_version"].as_str().unwrap_or("?")), it);
            r.extend([
                fmt_s(faiss_per_iter.unwrap_or(f64::NAN)),
                format!("{:.6}", v["final_obj_per_point"].as_f64().unwrap_or(f64::NAN)),
                "1.00x".into(),
            ]);
            table.row(r);
            let mut r = common("FAISS iteration 0".into(), 1);
            r.extend([fmt_s(faiss_first.unwrap_or(f64::NAN)), "".into(), "".into()]);
            table.row(r);
            notes.push(format!(
                "FAISS train() wall time {} s (random init, all {n} points).",
                fmt_s(v["train_s"].as_f64().unwrap_or(f64::NAN))
            ));
        }
        PyOutcome::Unavailable(why) => {
            let mut r = common("FAISS".into(), 0);
            r.extend(["not run".into(), "".into(), "".into()]);
            table.row(r);
            notes.push(format!(
                "FAISS baseline not run: {why}. (`pip install faiss-cpu numpy` to compare; script {}.)",
                script("faiss_kmeans.py").display()
            ));
        }
    }
    let mut out = table.render();
    let _ = writeln!(
        out,
        "vpr: k-means++ seeding on {} points took {} s (not in s/iteration); {:.1}% of point-iterations needed the full K-way search (Hamerly pruning).",
        n.min(cfg.init_max_points.max(k)),
        fmt_s(init_s),
        100.0 * searched_frac
    );
    let _ = writeln!(
        out,
        "Data: {n} x {d} points from {} Gaussian clusters (noise {}), L2-normalised, seed {}; generated in {} s.",
        cfg.clusters,
        cfg.noise,
        cfg.seed,
        fmt_s(gen_s)
    );
    for note in notes {
        let _ = writeln!(out, "{note}");
    }
    let _ = writeln!(
        out,
        "inertia/point = sum of squared distances at the last assignment / points (lower is better; seeding differs: vpr k-means++, FAISS random). Load average before/after: {load_before} / {}.",
        load_average()
    );
    Ok(out)
}

// ---------------------------------------------------------------------------
// PCA.

/// One matrix shape of [`pca_bench`].
#[derive(Debug, Clone, PartialEq)]
pub struct PcaCase {
    /// Samples.
    pub n: usize,
    /// Input dimension.
    pub dim: usize,
    /// Output dimension.
    pub n_components: usize,
    /// vpr's solver ([`PcaSolver::Auto`] picks the route from the shape).
    pub solver: PcaSolver,
}

/// The generated matrices' spectrum (see [`low_rank_matrix`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Spectrum {
    /// Latent factors (default 512).
    pub rank: usize,
    /// Factor `i` has strength `(1 + i)^-decay` (default 0.6).
    pub decay: f32,
    /// Isotropic noise strength relative to a factor of strength 1 (default 0.05).
    pub noise: f32,
}

impl Default for Spectrum {
    fn default() -> Self {
        Spectrum { rank: 512, decay: 0.6, noise: 0.05 }
    }
}

/// Parameters of [`pca_bench`].
#[derive(Debug, Clone, PartialEq)]
pub struct PcaBenchConfig {
    /// Shapes to run (default: 20 000 x 1024 -> 256, the covariance route; 10 000 x 10 240 ->
    /// 2048, VLAD whitened as in the paper, the Gram route). 10 000 x 215 040 -> 2048 (SPVP) is
    /// `--cases 10000x215040:2048`: about 25 minutes with numpy beside it.
    pub cases: Vec<PcaCase>,
    /// Spectrum of the generated matrices.
    pub spectrum: Spectrum,
    /// Threads for both sides; 0 = one per core (default 0).
    pub threads: usize,
    /// Seed of the data and of the randomised solvers (default 0).
    pub seed: u64,
    /// Leading eigenvalues compared between implementations (default 10).
    pub n_eig_check: usize,
    /// The exact Python baselines (numpy `eigh`, sklearn `'full'`) only run
    /// when `min(n, dim)` is at most this (default 10 000; numpy's f64 Gram of 10 000 samples
    /// takes a few minutes, sklearn 'full' longer).
    pub exact_baseline_limit: usize,
    /// Python interpreter (default `python3`).
    pub python: String,
    /// Run the Python baselines (default true).
    pub baselines: bool,
    /// Which of them, by the script's names (`numpy`, `sklearn_full`, `sklearn_rand`,
    /// `sklearn_rand_matched`; default all four, the exact ones only under
    /// [`PcaBenchConfig::exact_baseline_limit`]).
    pub methods: Vec<String>,
}

impl Default for PcaBenchConfig {
    fn default() -> Self {
        Self {
            cases: vec![
                PcaCase { n: 20_000, dim: 1024, n_components: 256, solver: PcaSolver::Auto },
                PcaCase { n: 10_000, dim: 10_240, n_components: 2048, solver: PcaSolver::Auto },
            ],
            spectrum: Spectrum::default(),
            threads: 0,
            seed: 0,
            n_eig_check: 10,
            exact_baseline_limit: 10_000,
            python: "python3".into(),
            baselines: true,
            methods: ["numpy", "sklearn_full", "sklearn_rand", "sklearn_rand_matched"].map(String::from).to_vec(),
        }
    }
}

/// The route [`Pca::fit_with`] takes for `solver` on an `n x d` matrix.
fn route_name(solver: PcaSolver, n: usize, d: usize, k: usize) -> String {
    let name = |s: PcaSolver| match s {
        PcaSolver::Covariance => "covariance (f32 GEMM blocks)".to_string(),
        PcaSolver::Gram => "gram (f32 GEMM blocks)".to_string(),
        PcaSolver::Randomized { oversample, power_iters } => format!("randomized l={} q={power_iters}", k + oversample),
        PcaSolver::Auto => "auto".to_string(),
    };
    match solver {
        PcaSolver::Auto => format!("auto: {}", name(auto_route(n, d, k))),
        s => name(s),
    }
}

fn max_rel_diff(ours: &[f64], theirs: &[f64]) -> Option<f64> {
    let m = ours.len().min(theirs.len());
    if m == 0 {
        return None;
    }
    Some(
        (0..m)
            .map(|i| (ours[i] - theirs[i]).abs() / theirs[i].abs().max(f64::MIN_POSITIVE))
            .fold(0.0, f64::max),
    )
}

/// Benchmarks [`Pca::fit_with`] against numpy and scikit-learn on the same
/// generated matrices and returns a printable table: fit seconds, the ratio
/// vpr / baseline, and the largest relative difference between vpr's and the
/// baseline's top [`PcaBenchConfig::n_eig_check`] eigenvalues.
pub fn pca_bench(cfg: &PcaBenchConfig) -> Result<String> {
    let threads = resolve_threads(cfg.threads);
    let pool = thread_pool(threads)?;
    let load_before = load_average();
    let neig = cfg.n_eig_check.max(1);
    let mut table = Table::new(&["case", "implementation", "route", "fit s", "vpr / this", "explained var.", "vpr - this", &format!("top-{neig} eig rel diff")]);
    table.left = 3;
    let mut notes: Vec<String> = Vec::new();
    let mut blas: Option<String> = None;
    for case in &cfg.cases {
        let (n, d, k) = (case.n, case.dim, case.n_components);
        let label = format!("{n}x{d}->{k}");
        let x = pool.install(|| low_rank_matrix(n, d, &cfg.spectrum, cfg.seed))?;
        let pcfg = PcaConfig { solver: case.solver, ..PcaConfig::new(k, false, cfg.seed) };
        let (fit_s, pca) = pool.install(|| -> Result<_> {
            let t = Instant::now();
            let p = Pca::fit_with(x.view(), &pcfg).map_err(|e| anyhow!("vpr PCA fit on {label}: {e}"))?;
            Ok((t.elapsed().as_secs_f64(), p))
        })?;
        let ours: Vec<f64> = pca.eigenvalues.iter().take(neig).map(|&v| f64::from(v)).collect();
        let our_evr = pca.explained_variance_ratio;
        table.row(vec![
            label.clone(),
            "vpr".into(),
            route_name(case.solver, n, d, k),
            fmt_s(fit_s),
            "1.00x".into(),
            format!("{our_evr:.6}"),
            "".into(),
            "".into(),
        ]);
        if !cfg.baselines {
            continue;
        }
        let exact_ok = n.min(d) <= cfg.exact_baseline_limit;
        let wanted = |m: &str| cfg.methods.iter().any(|x| x == m);
        let mut methods = vec![];
        if exact_ok {
            methods.extend(["numpy", "sklearn_full"].into_iter().filter(|m| wanted(m)));
        }
        methods.extend(["sklearn_rand", "sklearn_rand_matched"].into_iter().filter(|m| wanted(m)));
        if methods.is_empty() {
            continue;
        }
        let dir = tempfile::tempdir().context("creating a temporary directory")?;
        let npy = dir.path().join("pca_matrix.npy");
        write_npy(&npy, x.view())?;
        drop(x);
        let args = vec![
            npy.display().to_string(),
            k.to_string(),
            methods.join(","),
            cfg.seed.to_string(),
            neig.to_string(),
            // The explained variance the matched baseline must reach within 1e-3 when numpy's
            // exact one is not computed in the same call: vpr's (exact to ~1e-4).
            our_evr.to_string(),
        ];
        match run_python(&cfg.python, &script("numpy_pca.py"), &args, threads) {
            PyOutcome::Ok(v) => {
                if blas.is_none() {
                    blas = Some(format!(
                        "numpy {} / scikit-learn {} with BLAS: {}",
                        v["numpy"].as_str().unwrap_or("?"),
                        v["sklearn"].as_str().unwrap_or("not installed"),
                        v["blas"].as_str().unwrap_or("unknown")
                    ));
                }
                for r in v["results"].as_array().into_iter().flatten() {
                    let method = r["method"].as_str().unwrap_or("?");
                    let (name, route) = match method {
                        "numpy" => ("numpy", if n > d { "f64 covariance + eigh" } else { "f64 gram + eigh" }),
                        "sklearn_full" => ("sklearn", "svd_solver=full"),
                        "sklearn_rand" => ("sklearn", "svd_solver=randomized"),
                        "sklearn_rand_matched" => ("sklearn", "randomized, matched to 1e-3"),
                        other => (other, ""),
                    };
                    if let Some(why) = r["skipped"].as_str() {
                        table.row(vec![label.clone(), name.into(), route.into(), "not run".into(), "".into(), "".into(), "".into(), why.into()]);
                        continue;
                    }
                    let their_s = r["fit_s"].as_f64().unwrap_or(f64::NAN);
                    let theirs: Vec<f64> =
                        r["eigenvalues"].as_array().into_iter().flatten().filter_map(|e| e.as_f64()).collect();
                    let route = r["route"].as_str().unwrap_or(route);
                    if let Some(tried) = r["tried"].as_array() {
                        let tried: Vec<&str> = tried.iter().filter_map(|t| t.as_str()).collect();
                        notes.push(format!("{label}: sklearn matched, fits tried (seconds, explained variance - exact): {}.", tried.join("; ")));
                    }
                    let their_evr = r["evr"].as_f64();
                    table.row(vec![
                        label.clone(),
                        name.into(),
                        route.into(),
                        fmt_s(their_s),
                        fmt_ratio(Some(fit_s / their_s)),
                        their_evr.map_or("-".into(), |e| format!("{e:.6}")),
                        their_evr.map_or("-".into(), |e| format!("{:+.1e}", our_evr - e)),
                        max_rel_diff(&ours, &theirs).map(|r| format!("{r:.2e}")).unwrap_or_else(|| "-".into()),
                    ]);
                }
                if !exact_ok {
                    notes.push(format!(
                        "{label}: numpy eigh and sklearn 'full' skipped (min(n, d) = {} > exact_baseline_limit {}).",
                        n.min(d),
                        cfg.exact_baseline_limit
                    ));
                }
            }
            PyOutcome::Unavailable(why) => {
                table.row(vec![label.clone(), "numpy/sklearn".into(), "".into(), "not run".into(), "".into(), "".into(), "".into(), "".into()]);
                notes.push(format!(
                    "{label}: Python baselines not run: {why}. (`pip install numpy scikit-learn` to compare; script {}.)",
                    script("numpy_pca.py").display()
                ));
            }
        }
    }
    let mut out = table.render();
    if let Some(b) = blas {
        let _ = writeln!(out, "{b}; run with {} unset and {threads} threads.", BLAS_ENV_REMOVED.join(" / "));
    }
    for note in notes {
        let _ = writeln!(out, "{note}");
    }
    let _ = writeln!(
        out,
        "Data: rank-{} factors with strengths (1+i)^-{} plus {}% isotropic noise, rows L2-normalised, seed {}. \
         explained var. = variance of all k components over the total (vpr - this > 0: vpr keeps more). \
         eig rel diff = max over the top {neig} of |vpr - this| / this (variances, denominator n - 1). vpr threads: {threads}. \
         Load average before/after: {load_before} / {}.",
        cfg.spectrum.rank,
        cfg.spectrum.decay,
        cfg.spectrum.noise * 100.0,
        cfg.seed,
        load_average()
    );
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clustered_points_are_deterministic_and_normalised() {
        let a = clustered_points(40_000, 8, 16, 0.1, 3);
        let b = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| clustered_points(40_000, 8, 16, 0.1, 3));
        assert_eq!(a, b);
        for r in a.rows() {
            assert!((r.dot(&r) - 1.0).abs() < 1e-4);
        }
        assert_ne!(a, clustered_points(40_000, 8, 16, 0.1, 4));
    }

    #[test]
    fn kmeans_bench_runs_end_to_end() {
        let cfg = KMeansBenchConfig {
            n_points: 2000,
            dim: 8,
            k: 4,
            clusters: 8,
            iters: 3,
            threads: 2,
            ..Default::default()
        };
        let t = kmeans_bench(&cfg).unwrap();
        println!("{t}");
        assert!(t.contains("vpr (mean of all iterations)"), "{t}");
        assert!(t.contains("FAISS"), "{t}");
    }

    #[test]
    fn kmeans_bench_says_when_python_is_missing() {
        let cfg = KMeansBenchConfig {
            n_points: 2000,
            dim: 8,
            k: 4,
            iters: 2,
            python: "/nonexistent/python3-for-vpr-test".into(),
            ..Default::default()
        };
        let t = kmeans_bench(&cfg).unwrap();
        assert!(t.contains("vpr (mean of all iterations)"), "{t}");
        assert!(t.contains("FAISS baseline not run"), "{t}");
        assert!(t.contains("not found"), "{t}");
    }

    fn tiny_pca(python: &str) -> PcaBenchConfig {
        PcaBenchConfig {
            cases: vec![
                PcaCase { n: 200, dim: 30, n_components: 5, solver: PcaSolver::Auto },
                PcaCase { n: 30, dim: 200, n_components: 5, solver: PcaSolver::Auto },
            ],
            spectrum: Spectrum { rank: 20, ..Default::default() },
            threads: 2,
            python: python.into(),
            ..Default::default()
        }
    }

    #[test]
    fn pca_bench_runs_end_to_end() {
        let t = pca_bench(&tiny_pca("python3")).unwrap();
        println!("{t}");
        assert!(t.contains("vpr"), "{t}");
        assert!(t.contains("200x30->5"), "{t}");
        assert!(t.contains("30x200->5"), "{t}");
        // With numpy present the exact baselines must agree with vpr closely.
        for line in t.lines().filter(|l| l.contains("numpy") && l.contains("eigh")) {
            let diff: f64 = line.split_whitespace().last().unwrap().parse().unwrap();
            assert!(diff < 1e-3, "{line}");
        }
    }

    #[test]
    fn pca_bench_says_when_python_is_missing() {
        let t = pca_bench(&tiny_pca("/nonexistent/python3-for-vpr-test")).unwrap();
        assert!(t.contains("vpr"), "{t}");
        assert!(t.contains("Python baselines not run"), "{t}");
    }

    #[test]
    fn relative_difference() {
        assert_eq!(max_rel_diff(&[1.0, 2.0], &[1.0, 2.0]), Some(0.0));
        assert!((max_rel_diff(&[1.1, 2.0], &[1.0, 2.0]).unwrap() - 0.1).abs() < 1e-12);
        assert_eq!(max_rel_diff(&[], &[1.0]), None);
    }
}
