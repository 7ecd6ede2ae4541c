//! `vpr serve`: the locator as a long-running HTTP service with a web page (crate `vpr-server`),
//! and `vpr serve load`: a closed-loop load test against a running service.

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use vpr_locate::{Locator, LocatorOptions};
use vpr_core::Place;
use vpr_server::{LocateService, Outcome};

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct ServeArgs {
    #[command(subcommand)]
    cmd: Option<ServeCmd>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Subcommand)]
enum ServeCmd {
    /// Load-test a running `vpr serve`: N clients post one photo back to back for a fixed time.
    Load(LoadArgs),
}

#[derive(Args)]
struct RunArgs {
    /// Index directory (`vpr index build`).
    #[arg(long, required = true)]
    index: Option<PathBuf>,
    /// Address to listen on. Loopback by default; any other address (e.g. 0.0.0.0:8080) also
    /// needs --allow-remote.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// Allow listening on an address other machines can reach (with --addr). Give an API key
    /// too, unless something in front of the service authenticates.
    #[arg(long)]
    allow_remote: bool,
    /// Require this API key on every route but the page and /healthz (clients send
    /// `Authorization: Bearer KEY` or `X-Api-Key: KEY`; the page asks for it once). Prefer the
    /// environment or --api-key-file: a command line is visible to other users of the machine.
    #[arg(long, env = "VPR_API_KEY", hide_env_values = true, value_name = "KEY", conflicts_with = "api_key_file")]
    api_key: Option<String>,
    /// Read the API key from this file (its first line).
    #[arg(long, value_name = "FILE")]
    api_key_file: Option<PathBuf>,
    /// Queries processed at once (each holds one network session).
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// ONNX Runtime threads per network session (default: cores / workers).
    #[arg(long)]
    threads: Option<usize>,
    /// Queries that may wait for a worker; more are refused with 503.
    #[arg(long, default_value_t = 32)]
    queue: usize,
    /// Largest accepted upload, in MiB (413 beyond).
    #[arg(long, default_value_t = 25)]
    max_upload_mb: usize,
    /// Largest accepted image, in megapixels (refused before decoding).
    #[arg(long, default_value_t = 50)]
    max_megapixels: u64,
    /// Largest accepted image side, in pixels (refused before decoding).
    #[arg(long, default_value_t = 16384)]
    max_side: u32,
    /// Whole-request timeout in seconds (upload, queue and work).
    #[arg(long, default_value_t = 30.0)]
    timeout_s: f64,
    /// Street context under the page's map from this tile server, a URL template with {z}, {x},
    /// {y} (e.g. `https://tile.example.org/{z}/{x}/{y}.png`; mind the server's usage policy).
    /// Off by default: the page then asks no other server for anything.
    #[arg(long, value_name = "URL_TEMPLATE")]
    tiles: Option<String>,
    #[command(flatten)]
    rank: RankArgs,
}

/// How matches are ranked: the same flags on `vpr query` and `vpr serve`.
#[derive(Args)]
pub struct RankArgs {
    /// Matches per query (for the service: when a request does not ask for a number).
    #[arg(long, default_value_t = 10)]
    pub top: usize,
    /// Inverted lists scanned per query (IVF indexes).
    #[arg(long, default_value_t = 32)]
    pub nprobe: usize,
    /// Re-rank the top K by geometric verification, e.g. `rerank(xfeat;k=100)` (default: as the
    /// index was built; the index must keep the matching local features).
    #[arg(long, conflicts_with = "no_rerank")]
    pub rerank: Option<String>,
    /// First-stage order only, even if the index could re-rank.
    #[arg(long)]
    pub no_rerank: bool,
}

impl RankArgs {
    /// The re-ranking asked for.
    pub fn rerank_mode(&self) -> Result<vpr_locate::Rerank> {
        Ok(match (&self.rerank, self.no_rerank) {
            (_, true) => vpr_locate::Rerank::Off,
            (Some(s), false) => vpr_locate::Rerank::With(s.parse().map_err(|e: String| anyhow::anyhow!("--rerank: {e}"))?),
            (None, false) => vpr_locate::Rerank::Index,
        })
    }
}

#[derive(Args)]
struct LoadArgs {
    /// The photo to post.
    image: PathBuf,
    /// The service.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// Concurrent clients (one keep-alive connection each).
    #[arg(long, default_value_t = 32)]
    clients: usize,
    /// Seconds to run.
    #[arg(long, default_value_t = 60.0)]
    duration_s: f64,
    /// Stop after this many requests even if time is left.
    #[arg(long, default_value_t = 1_000_000)]
    max_requests: u64,
    /// Matches asked for per request.
    #[arg(long, default_value_t = 10)]
    top: usize,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Report every this many seconds too: requests, latency p50/p99 and the server's resident
    /// memory (from its /metrics) — a soak's timeline, printed, in the JSON and in --plot.
    #[arg(long, value_name = "SECONDS")]
    interval_s: Option<f64>,
    /// Draw the timeline into this folder: latency.png/.svg (p50, p99 per interval) and
    /// memory.png/.svg (the server's resident memory). Needs --interval-s.
    #[arg(long, value_name = "DIR", requires = "interval_s")]
    plot: Option<PathBuf>,
    /// The service's API key, when it needs one (sent as a bearer token).
    #[arg(long, env = "VPR_API_KEY", hide_env_values = true, value_name = "KEY")]
    api_key: Option<String>,
    /// 503 answers (the queue full) are the documented answer to overload, not failures: with
    /// this flag they do not make the run fail.
    #[arg(long)]
    allow_503: bool,
}

/// The locator behind the HTTP layer.
struct LocatorService {
    locator: Locator,
    info: serde_json::Value,
}

impl LocateService for LocatorService {
    fn items(&self) -> Vec<Place> {
        self.locator.items().to_vec()
    }

    fn locate(&self, image: &image::RgbImage, top: usize) -> Result<Outcome> {
        let r = self.locator.locate_image(image, top)?;
        let t = r.timings;
        let timings_ms =
            BTreeMap::from([
                ("features".to_string(), t.features_ms),
                ("pool".into(), t.pool_ms),
                ("search".into(), t.search_ms),
                ("rerank".into(), t.rerank_ms),
            ]);
        Ok(Outcome { matches: r.matches, estimate: r.estimate, timings_ms })
    }

    fn info(&self) -> serde_json::Value {
        self.info.clone()
    }
}

pub fn run(home: &Path, a: ServeArgs) -> Result<()> {
    match a.cmd {
        Some(ServeCmd::Load(l)) => load(l),
        None => serve(home, a.run),
    }
}

fn serve(home: &Path, a: RunArgs) -> Result<()> {
    let Some(index) = a.index else { bail!("--index is required") };
    if a.workers == 0 || a.rank.top == 0 || a.timeout_s <= 0.0 || a.max_upload_mb == 0 {
        bail!("--workers, --top, --timeout-s and --max-upload-mb must be positive");
    }
    if let Some(t) = &a.tiles {
        vpr_server::check_tile_url(t).map_err(|e| anyhow::anyhow!("--tiles: {e}"))?;
    }
    if !a.addr.ip().is_loopback() && !a.allow_remote {
        bail!("--addr {}: not a loopback address, so other machines could reach the service; add --allow-remote to mean it (and --api-key-file, unless something in front authenticates)", a.addr);
    }
    let api_key = match (&a.api_key, &a.api_key_file) {
        (Some(k), _) => Some(k.trim().to_string()),
        (None, Some(f)) => {
            let text = std::fs::read_to_string(f).with_context(|| format!("--api-key-file {}: cannot read", f.display()))?;
            Some(text.lines().next().unwrap_or("").trim().to_string())
        }
        (None, None) => None,
    };
    if let Some(k) = &api_key {
        vpr_server::check_api_key(k).map_err(|e| anyhow::anyhow!("API key: {e}"))?;
    }
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let threads = a.threads.unwrap_or((cores / a.workers).max(1));
    let limits = vpr_data::ImageLimits { max_side: a.max_side, max_pixels: a.max_megapixels.saturating_mul(1_000_000) };
    let rerank = a.rank.rerank_mode()?;
    let opts = LocatorOptions { workers: a.workers, threads, nprobe: a.rank.nprobe, limits, rerank, ..Default::default() };
    let t = std::time::Instant::now();
    let open = {
        let (home, index, workers) = (home.to_path_buf(), index.clone(), a.workers);
        move || -> Result<Arc<dyn LocateService>> {
            let locator = Locator::open(&home, &index, opts.clone()).with_context(|| format!("{}: cannot open the index", index.display()))?;
            let info = serde_json::json!({
                "index": index.display().to_string(),
                "pipeline": locator.model().header.pipeline.to_string(),
                "rerank": locator.rerank().map(|r| r.to_string()),
                "images": locator.items().len(),
                "workers": workers,
                "threads_per_worker": threads,
            });
            Ok(Arc::new(LocatorService { locator, info }))
        }
    };
    let svc = open()?;
    let n = svc.items().len();
    let cfg = vpr_server::Config {
        max_upload_bytes: a.max_upload_mb << 20,
        image_limits: limits,
        workers: a.workers,
        queue: a.queue,
        request_timeout: Duration::from_secs_f64(a.timeout_s),
        default_top: a.rank.top.min(100),
        tile_url: a.tiles.clone(),
        api_key: api_key.clone(),
        ..Default::default()
    };
    let (router, reloader) = vpr_server::router_with_reload(svc, cfg);
    // Two async threads are plenty for HTTP; the CPU work runs on the blocking pool, bounded by
    // the workers semaphore (plus two thumbnail jobs).
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(a.addr).await.with_context(|| format!("cannot listen on {}", a.addr))?;
        let local = listener.local_addr()?;
        if !local.ip().is_loopback() && api_key.is_none() {
            tracing::warn!("vpr serve: listening on {local}, not loopback, without an API key: anyone who can reach it can query it");
        }
        // Tests and scripts read this line to learn the port (with --addr 127.0.0.1:0).
        let keyed = if api_key.is_some() { "; API key required" } else { "" };
        tracing::info!("vpr serve: listening on http://{local} ({n} images, index opened in {:.1} s{keyed})", t.elapsed().as_secs_f64());
        reload_on_sighup(reloader, n, Arc::new(open));
        vpr_server::serve(listener, router, shutdown_signal()).await.context("server failed")?;
        tracing::info!("vpr serve: stopped");
        Ok::<_, anyhow::Error>(())
    })
}

/// SIGHUP reopens the index (e.g. after `vpr index add`) and swaps it in while the service keeps
/// answering; if it cannot be opened, the service says why and keeps the index it has.
fn reload_on_sighup(reloader: vpr_server::Reloader, mut n: usize, open: Arc<dyn Fn() -> Result<Arc<dyn LocateService>> + Send + Sync>) {
    #[cfg(unix)]
    tokio::spawn(async move {
        let Ok(mut hup) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) else {
            tracing::warn!("vpr serve: cannot listen for SIGHUP; reloading needs a restart");
            return;
        };
        while hup.recv().await.is_some() {
            let t = std::time::Instant::now();
            let open = open.clone();
            match tokio::task::spawn_blocking(move || open()).await {
                Ok(Ok(svc)) => {
                    let now = reloader.swap(svc);
                    tracing::info!("vpr serve: reloaded the index: {now} images (was {n}) in {:.1} s", t.elapsed().as_secs_f64());
                    n = now;
                }
                Ok(Err(e)) => tracing::warn!("vpr serve: reload failed, still serving the index as it was ({n} images): {e:#}"),
                Err(e) => tracing::warn!("vpr serve: reload failed ({e}), still serving the index as it was"),
            }
        }
    });
    #[cfg(not(unix))]
    let _ = (reloader, n, open);
}

/// Ctrl-C or SIGTERM: stop accepting, finish what is in flight.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}

fn load(a: LoadArgs) -> Result<()> {
    let body = std::fs::read(&a.image).with_context(|| format!("{}: cannot read", a.image.display()))?;
    let content_type = match image::guess_format(&body) {
        Ok(image::ImageFormat::Png) => "image/png",
        Ok(image::ImageFormat::WebP) => "image/webp",
        Ok(image::ImageFormat::Jpeg) => "image/jpeg",
        _ => "application/octet-stream",
    };
    let cfg = vpr_server::load::LoadConfig {
        addr: a.addr,
        clients: a.clients.max(1),
        duration: Duration::from_secs_f64(a.duration_s.max(0.1)),
        max_requests: a.max_requests,
        body: body.into(),
        content_type: content_type.into(),
        top: a.top,
        interval: a.interval_s.filter(|s| *s > 0.0).map(Duration::from_secs_f64),
        api_key: a.api_key.clone(),
    };
    tracing::info!("vpr serve load: {} clients for {:.0} s against http://{}", cfg.clients, a.duration_s, a.addr);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let r = rt.block_on(vpr_server::load::run(cfg))?;
    println!(
        "{} clients, {:.1} s: {} requests, {} ok, {} errors; {:.2} requests/s; latency p50 {:.0} ms, p90 {:.0} ms, p99 {:.0} ms, max {:.0} ms",
        r.clients, r.seconds, r.requests, r.ok, r.errors, r.requests_per_s, r.p50_ms, r.p90_ms, r.p99_ms, r.max_ms
    );
    for e in &r.sample_errors {
        println!("  error: {e}");
    }
    if !r.timeline.is_empty() {
        println!("  {:>7}  {:>8}  {:>8}  {:>8}  {:>10}", "t (s)", "requests", "p50 ms", "p99 ms", "server RSS");
        for i in &r.timeline {
            let rss = i.rss_bytes.map_or("—".to_string(), vpr_core::memory::human_bytes);
            println!("  {:>7.0}  {:>8}  {:>8.0}  {:>8.0}  {:>10}", i.t_s, i.requests, i.p50_ms, i.p99_ms, rss);
        }
        if let Some(g) = r.rss_growth_after_warmup {
            println!("  server resident memory after warm-up (first tenth): {:+.1} %", 100.0 * g);
        }
    }
    if let Some(p) = &a.json {
        vpr_data::write_atomic(p, &serde_json::to_vec_pretty(&r)?).with_context(|| p.display().to_string())?;
    }
    if let Some(dir) = &a.plot {
        plot_timeline(&r, dir)?;
    }
    let failed = if a.allow_503 { r.errors - r.statuses.get(&503).copied().unwrap_or(0) } else { r.errors };
    if failed > 0 {
        bail!("{failed} of {} requests failed", r.requests);
    }
    Ok(())
}

/// latency.png/.svg and memory.png/.svg of a load test's timeline.
fn plot_timeline(r: &vpr_server::load::LoadReport, dir: &Path) -> Result<()> {
    use vpr_plot::chart::{nice_ticks, LineChart, Series};
    std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    let t_max = r.timeline.last().map_or(1.0, |i| i.t_s);
    let line = |label: &str, i: usize, pts: Vec<(f64, f64)>| {
        let (color, dashed) = vpr_plot::chart::style(i);
        Series { label: label.into(), color, dashed, points: pts }
    };
    let chart = |title: String, y_label: &str, series: Vec<Series>| {
        let y_max = series.iter().flat_map(|s| s.points.iter().map(|p| p.1)).filter(|v| v.is_finite()).fold(0.0f64, f64::max).max(1e-9) * 1.1;
        LineChart {
            title,
            x_label: "seconds since the start".into(),
            y_label: y_label.into(),
            x_range: (0.0, t_max),
            y_range: (0.0, y_max),
            x_ticks: nice_ticks(0.0, t_max, 6),
            y_ticks: nice_ticks(0.0, y_max, 5),
            y_percent: false,
            series,
            markers: r.timeline.len() <= 30,
        }
    };
    let pts = |f: &dyn Fn(&vpr_server::load::Interval) -> f64| r.timeline.iter().map(|i| (i.t_s, f(i))).collect::<Vec<_>>();
    let latency = chart(
        format!("{} clients: latency per {:.0} s ({:.1} requests/s)", r.clients, t_max / r.timeline.len() as f64, r.requests_per_s),
        "ms",
        vec![line("p50", 0, pts(&|i| i.p50_ms)), line("p99", 1, pts(&|i| i.p99_ms))],
    );
    let growth = r.rss_growth_after_warmup.map_or(String::new(), |g| format!(" ({:+.1} % after warm-up)", 100.0 * g));
    let memory = chart(
        format!("server resident memory{growth}"),
        "MB",
        vec![line("RSS", 0, pts(&|i| i.rss_bytes.map_or(f64::NAN, |b| b as f64 / 1e6)))],
    );
    for (name, c) in [("latency", latency), ("memory", memory)] {
        c.render().save(&dir.join(name)).with_context(|| format!("{}: cannot write the {name} plot", dir.display()))?;
    }
    tracing::info!("plots: {}/latency.png, {}/memory.png", dir.display(), dir.display());
    Ok(())
}
