//! `vpr bench verify`: geometric verification beside OpenCV on the same inputs.
//!
//! Two parts, both on one thread per engine (re-ranking parallelises over candidates, so one
//! verification is the unit that matters):
//!
//! * **Model fitting.** Planted correspondences (200 inliers of a random homography or
//!   two-view geometry with Gaussian noise, plus 200 uniform outliers; 20 seeds per row) fitted by
//!   vpr-verify and by `cv2.findHomography` / `cv2.findFundamentalMat` with the same threshold,
//!   confidence and iteration cap: inliers, precision and recall against the planted inliers,
//!   the model's error on held-out true correspondences, time per call.
//! * **One verification** (what re-ranking does per candidate): 1000 vs 1000 64-D features
//!   (500 re-observed through a homography), matched (nearest neighbour, Lowe's ratio, mutual)
//!   and fitted: vpr-verify's default (int8 kernel) and its f32 kernel against OpenCV's
//!   `BFMatcher` + `findHomography(USAC_MAGSAC)`, plus a 100-candidate re-rank on 1 and 2 threads.
//!
//! OpenCV runs through the embedded `scripts/opencv_verify.py`; without Python or
//! `opencv-python-headless` the vpr rows are still printed and the table says why.

use crate::load_average;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;
use vpr_verify::matching::Kernel;
use vpr_verify::quant::{to_f16, DbDescriptors};
use vpr_verify::ransac::{find_fundamental, find_homography, FundamentalSolver, RansacConfig};
use vpr_verify::rerank::{rerank, verify_prepared, CandidateFeatures, QueryFeatures, RerankConfig, VerifyConfig};
use vpr_verify::synth::{self, PlantedPairs};

#[derive(Args, Clone, Debug)]
pub struct BenchVerifyArgs {
    /// Planted sets per (model, noise) row.
    #[arg(long, default_value_t = 20)]
    pub seeds: u64,
    /// Timed calls per measurement (the median is reported).
    #[arg(long, default_value_t = 7)]
    pub reps: usize,
    /// Python with opencv-python-headless and numpy.
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Skip the OpenCV side.
    #[arg(long)]
    pub no_opencv: bool,
}

const THRESHOLD: f64 = 3.0;
const NOISE: [f64; 2] = [0.5, 1.0];

/// One measured fit or verification.
#[derive(Clone, Debug)]
struct FitRow {
    kind: &'static str,
    sigma: f64,
    method: String,
    inliers: f64,
    precision: f64,
    recall: f64,
    /// Mean error on held-out true correspondences; None when no model came back.
    error_px: Option<f64>,
    time_ms: f64,
}

/// One match-and-verify of a feature pair.
#[derive(Clone, Debug)]
struct PairRow {
    pair: String,
    method: String,
    matches: usize,
    inliers: usize,
    /// The whole verification, and the descriptor matching alone.
    time_ms: f64,
    match_ms: f64,
}

fn median_ms<T>(reps: usize, mut f: impl FnMut() -> T) -> f64 {
    std::hint::black_box(f());
    let mut t: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let s = Instant::now();
            std::hint::black_box(f());
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn flat(p: &[[f64; 2]]) -> Vec<f64> {
    p.iter().flat_map(|q| [q[0], q[1]]).collect()
}

fn write_planted(dir: &Path, name: &str, p: &PlantedPairs) -> Result<()> {
    let w = |suffix: &str, shape: &[usize], v: &[f64]| vpr_data::npy::write(&dir.join(format!("{name}_{suffix}.npy")), shape, v).with_context(|| format!("writing {name}_{suffix}.npy"));
    w("x1", &[p.x1.len(), 2], &flat(&p.x1))?;
    w("x2", &[p.x2.len(), 2], &flat(&p.x2))?;
    w("inlier", &[p.is_inlier.len()], &p.is_inlier.iter().map(|&b| b as u8 as f64).collect::<Vec<_>>())?;
    w("eval_x1", &[p.eval_x1.len(), 2], &flat(&p.eval_x1))?;
    w("eval_x2", &[p.eval_x2.len(), 2], &flat(&p.eval_x2))
}

fn write_features(dir: &Path, name: &str, q: &synth::Features, c: &synth::Features) -> Result<()> {
    for (suffix, a) in [("qkp", &q.kp), ("qdesc", &q.desc), ("ckp", &c.kp), ("cdesc", &c.desc)] {
        let v: Vec<f32> = a.iter().copied().collect();
        vpr_data::npy::write(&dir.join(format!("{name}_{suffix}.npy")), &[a.nrows(), a.ncols()], &v).with_context(|| format!("writing {name}_{suffix}.npy"))?;
    }
    Ok(())
}

pub fn verify_bench(a: BenchVerifyArgs) -> Result<()> {
    let dir = tempfile::Builder::new().prefix("vpr-bench-verify-").tempdir().context("creating a temporary folder")?;
    let load_before = load_average();
    // The fitting configuration both engines get: 3 px, confidence 0.999, at most 2000 samples.
    let base = RansacConfig { threshold: THRESHOLD, max_iterations: 2000, confidence: 0.999, ..RansacConfig::default() };
    let mut rows: Vec<FitRow> = Vec::new();
    let mut fits = Vec::new();
    let pool1 = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool1.install(|| -> Result<()> {
        for kind in ["H", "F"] {
            for &sigma in &NOISE {
                let mut acc = Vec::new();
                for seed in 0..a.seeds {
                    let p = if kind == "H" { synth::planted_homography(200, 200, sigma, seed) } else { synth::planted_fundamental(200, 200, sigma, seed) };
                    let name = format!("{kind}_s{sigma}_{seed}");
                    write_planted(dir.path(), &name, &p)?;
                    fits.push(serde_json::json!({"name": name, "kind": kind}));
                    let cfg = RansacConfig { seed, ..base.clone() };
                    let run = || if kind == "H" { find_homography(&p.x1, &p.x2, &cfg, None) } else { find_fundamental(&p.x1, &p.x2, &cfg, FundamentalSolver::SevenPoint, None) };
                    let r = run()?;
                    let ms = median_ms(a.reps, || run().map(|r| r.num_inliers));
                    let err = if kind == "H" { synth::homography_error(&r.model, &p) } else { synth::fundamental_error(&r.model, &p) };
                    let (prec, rec) = synth::mask_quality(&r.inliers, &p.is_inlier);
                    acc.push((r.num_inliers as f64, prec, rec, Some(err), ms));
                }
                rows.push(summarise(kind, sigma, "vpr-verify (MAGSAC++-style scoring, LO)", &acc));
            }
        }
        Ok(())
    })?;

    // One verification: a true match, and a hard negative (300 descriptor matches, no geometry).
    let (q, c) = synth::feature_pair(1000, 500, 64, 0.5, 1.0, true, 1);
    let (qn, cn) = synth::feature_pair(1000, 300, 64, 0.5, 1.0, false, 2);
    write_features(dir.path(), "true_match", &q, &c)?;
    write_features(dir.path(), "hard_negative", &qn, &cn)?;
    let mut pair_rows: Vec<PairRow> = Vec::new();
    pool1.install(|| -> Result<()> {
        for (name, q, c) in [("true_match", &q, &c), ("hard_negative", &qn, &cn)] {
            let qf = QueryFeatures::new(q.kp.view(), q.desc.view())?;
            for (label, kernel, desc) in [
                ("vpr-verify default (int8 kernel, f16 stored)", Kernel::Int8, DbDescriptors::F16(to_f16(c.desc.view()))),
                ("vpr-verify f32 kernel", Kernel::Auto, DbDescriptors::F32(c.desc.clone())),
            ] {
                let mut cfg = VerifyConfig::default();
                cfg.matching.kernel = kernel;
                let mut scratch = Default::default();
                let v = verify_prepared(&qf, c.kp.view(), &desc, &cfg, &mut scratch)?;
                let time_ms = median_ms(a.reps * 3, || verify_prepared(&qf, c.kp.view(), &desc, &cfg, &mut scratch).map(|v| v.inliers));
                let match_ms = median_ms(a.reps * 3, || vpr_verify::matching::match_packed(qf.packed(), &desc, &cfg.matching, &mut scratch).map(|m| m.len()));
                pair_rows.push(PairRow { pair: name.into(), method: label.into(), matches: v.matches.len(), inliers: v.inliers, time_ms, match_ms });
            }
        }
        Ok(())
    })?;
    // Re-ranking a 100-candidate shortlist: the true match at rank 37 among hard negatives.
    let qf = QueryFeatures::new(q.kp.view(), q.desc.view())?;
    let db: Vec<CandidateFeatures> = (0..100u64)
        .map(|i| {
            let f = if i == 37 { c.clone() } else { synth::feature_pair(1000, 300, 64, 0.5, 1.0, false, 100 + i).1 };
            CandidateFeatures { kp: f.kp, desc: DbDescriptors::F16(to_f16(f.desc.view())) }
        })
        .collect();
    let shortlist: Vec<(u32, f32)> = (0..100u32).map(|i| (i, 1.0 - i as f32 * 1e-3)).collect();
    let mut rerank_rows = Vec::new();
    for threads in [1, 2] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
        let rc = RerankConfig::default();
        let run = || pool.install(|| rerank(&qf, &shortlist, |id: &u32| Some(&db[*id as usize]), &rc));
        let top = run()?.first().map(|r| r.id);
        rerank_rows.push((threads, median_ms(a.reps.min(5), run), top));
    }

    let opencv = if a.no_opencv {
        Err(anyhow::anyhow!("--no-opencv"))
    } else {
        let conf = serde_json::json!({"fits": fits, "pairs": [{"name": "true_match"}, {"name": "hard_negative"}], "threshold": THRESHOLD, "confidence": 0.999, "max_iterations": 2000, "ratio": vpr_verify::MatchConfig::default().ratio, "reps": a.reps});
        opencv_side(&a.python, dir.path(), &conf)
    };
    let mut notes = Vec::new();
    let mut cv_pairs = Vec::new();
    match opencv {
        Ok(res) => {
            notes.push(format!("OpenCV reference: {}", res.get("reference").map(|r| r.to_string()).unwrap_or_default()));
            let cv_fits = res.get("fits").and_then(|f| f.as_array()).cloned().unwrap_or_default();
            for kind in ["H", "F"] {
                for &sigma in &NOISE {
                    let prefix = format!("{kind}_s{sigma}_");
                    let mut methods: Vec<String> = cv_fits.iter().filter_map(|r| r["method"].as_str().map(String::from)).filter(|m| m.contains(if kind == "H" { "Homography" } else { "Fundamental" })).collect();
                    methods.sort();
                    methods.dedup();
                    for m in methods {
                        let acc: Vec<_> = cv_fits
                            .iter()
                            .filter(|r| r["method"] == m.as_str() && r["name"].as_str().is_some_and(|n| n.starts_with(&prefix)))
                            .map(|r| (r["inliers"].as_f64().unwrap_or(0.0), r["precision"].as_f64().unwrap_or(0.0), r["recall"].as_f64().unwrap_or(0.0), r["error_px"].as_f64(), r["time_ms"].as_f64().unwrap_or(f64::NAN)))
                            .collect();
                        rows.push(summarise(kind, sigma, &m, &acc));
                    }
                }
            }
            for p in res.get("pairs").and_then(|f| f.as_array()).cloned().unwrap_or_default() {
                cv_pairs.push(PairRow {
                    pair: p["name"].as_str().unwrap_or("?").to_string(),
                    method: p["method"].as_str().unwrap_or("?").to_string(),
                    matches: p["matches"].as_u64().unwrap_or(0) as usize,
                    inliers: p["inliers"].as_u64().unwrap_or(0) as usize,
                    time_ms: p["time_ms"].as_f64().unwrap_or(f64::NAN),
                    match_ms: p["match_ms"].as_f64().unwrap_or(f64::NAN),
                });
            }
        }
        Err(e) => notes.push(format!("OpenCV not run: {e:#}")),
    }
    println!("{}", format_report(&rows, &pair_rows, &cv_pairs, &rerank_rows, &notes, a.seeds, &load_before));
    Ok(())
}

fn summarise(kind: &'static str, sigma: f64, method: &str, acc: &[(f64, f64, f64, Option<f64>, f64)]) -> FitRow {
    let n = acc.len().max(1) as f64;
    let errs: Vec<f64> = acc.iter().filter_map(|r| r.3).collect();
    let mut times: Vec<f64> = acc.iter().map(|r| r.4).collect();
    times.sort_by(f64::total_cmp);
    FitRow {
        kind,
        sigma,
        method: method.into(),
        inliers: acc.iter().map(|r| r.0).sum::<f64>() / n,
        precision: acc.iter().map(|r| r.1).sum::<f64>() / n,
        recall: acc.iter().map(|r| r.2).sum::<f64>() / n,
        error_px: vpr_core::stats::median(&errs),
        time_ms: times.get(times.len() / 2).copied().unwrap_or(f64::NAN),
    }
}

fn opencv_side(python: &str, dir: &Path, conf: &serde_json::Value) -> Result<serde_json::Value> {
    match std::process::Command::new(python).args(["-c", "import cv2, numpy"]).output() {
        Ok(o) if o.status.success() => {}
        Ok(o) => bail!("`{python} -c 'import cv2, numpy'` failed ({}); install with `pip install opencv-python-headless numpy`", String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")),
        Err(e) => bail!("cannot run {python}: {e}"),
    }
    std::fs::write(dir.join("config.json"), serde_json::to_vec(conf)?)?;
    let script = crate::scripts::path("opencv_verify.py")?;
    let out = std::process::Command::new(python).arg(&script).arg(dir).env("OMP_NUM_THREADS", "1").output().with_context(|| format!("running {}", script.display()))?;
    if !out.status.success() {
        bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    }
    let p = dir.join("opencv_results.json");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", p.display()))
}

fn format_report(rows: &[FitRow], pairs: &[PairRow], cv_pairs: &[PairRow], rerank_rows: &[(usize, f64, Option<u32>)], notes: &[String], seeds: u64, load_before: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "## Model fitting: 200 planted inliers + 200 outliers, {seeds} seeds per row, {THRESHOLD} px, confidence 0.999, <= 2000 samples, 1 thread");
    let _ = writeln!(s, "| model | noise px | method | inliers | precision | recall | median error px | ms / fit | x (OpenCV best / this) |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|");
    let mut sorted: Vec<&FitRow> = rows.iter().collect();
    sorted.sort_by(|a, b| (a.kind != "H").cmp(&(b.kind != "H")).then(a.sigma.total_cmp(&b.sigma)).then(a.method.starts_with("OpenCV").cmp(&b.method.starts_with("OpenCV"))));
    for r in &sorted {
        let best_cv = rows.iter().filter(|o| o.kind == r.kind && o.sigma == r.sigma && o.method.starts_with("OpenCV")).map(|o| o.time_ms).min_by(f64::total_cmp);
        let ratio = match best_cv {
            Some(cv) if !r.method.starts_with("OpenCV") => format!("{:.2}", cv / r.time_ms),
            _ => String::new(),
        };
        let err = r.error_px.map_or("no model".into(), |e| format!("{e:.3}"));
        let _ = writeln!(s, "| {} | {} | {} | {:.1} | {:.3} | {:.3} | {err} | {:.3} | {ratio} |", r.kind, r.sigma, r.method, r.inliers, r.precision, r.recall, r.time_ms);
    }
    let _ = writeln!(s, "\n## One verification: 1000 vs 1000 64-D features, match (ratio, mutual) + homography, 1 thread");
    let _ = writeln!(s, "| pair | method | matches | inliers | ms (matching alone) | x (OpenCV / this) |");
    let _ = writeln!(s, "|---|---|---|---|---|---|");
    for r in pairs.iter().chain(cv_pairs) {
        let ratio = match cv_pairs.iter().find(|c| c.pair == r.pair) {
            Some(cv) if !r.method.starts_with("OpenCV") => format!("{:.2}", cv.time_ms / r.time_ms),
            _ => String::new(),
        };
        let _ = writeln!(s, "| {} | {} | {} | {} | {:.3} ({:.3}) | {ratio} |", r.pair, r.method, r.matches, r.inliers, r.time_ms, r.match_ms);
    }
    if !cv_pairs.is_empty() {
        let _ = writeln!(s, "(OpenCV's time includes the Python loop over its DMatch lists for the ratio and mutual tests, about 1 ms.)");
    }
    let _ = writeln!(s, "\n## Re-ranking 100 candidates (true match at rank 37, 99 hard negatives), f16 stored");
    for (threads, ms, top) in rerank_rows {
        let _ = writeln!(s, "{threads} thread(s): {ms:.1} ms per query ({:.2} ms per candidate); top-1 after re-ranking: {}", ms / 100.0, top.map_or("none".into(), |t| format!("candidate {t}{}", if t == 37 { " (the true match)" } else { "" })));
    }
    for n in notes {
        let _ = writeln!(s, "note: {n}");
    }
    let _ = writeln!(s, "load average before: {load_before}, after: {}", load_average());
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_has_every_section_without_opencv() {
        let rows = vec![summarise("H", 0.5, "vpr-verify", &[(200.0, 1.0, 1.0, Some(0.1), 0.2)])];
        let pairs = vec![PairRow { pair: "true_match".into(), method: "vpr".into(), matches: 500, inliers: 498, time_ms: 1.0, match_ms: 0.6 }];
        let text = format_report(&rows, &pairs, &[], &[(1, 80.0, Some(37))], &["OpenCV not run: --no-opencv".into()], 1, "0 0 0");
        for needle in ["## Model fitting", "| H | 0.5 | vpr-verify | 200.0", "## One verification", "candidate 37 (the true match)", "OpenCV not run"] {
            assert!(text.contains(needle), "{needle} missing from\n{text}");
        }
    }
}
