//! A closed-loop load test over loopback: N clients, each on its own keep-alive connection,
//! post the same photo back to back for a fixed time, then stop by themselves. Reports
//! throughput, latency percentiles and every non-200 answer or transport error.

use crate::client::Client;
use anyhow::Result;
use axum::body::Bytes;
use serde::Serialize;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct LoadConfig {
    pub addr: SocketAddr,
    pub clients: usize,
    pub duration: Duration,
    /// Upper bound on requests over all clients (the test also stops at `duration`).
    pub max_requests: u64,
    pub body: Bytes,
    pub content_type: String,
    pub top: usize,
    /// Also report per interval of this length (requests, latency percentiles and the server's
    /// resident memory from its /metrics): a soak's timeline.
    pub interval: Option<Duration>,
    /// Sent as `Authorization: Bearer KEY` when the service needs a key.
    pub api_key: Option<String>,
}

/// One interval of a load test's timeline.
#[derive(Clone, Debug, Serialize)]
pub struct Interval {
    /// End of the interval, seconds from the start.
    pub t_s: f64,
    pub requests: u64,
    pub ok: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    /// The server's `process_resident_memory_bytes` sampled at the end of the interval.
    pub rss_bytes: Option<u64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct LoadReport {
    pub clients: usize,
    pub seconds: f64,
    pub requests: u64,
    pub ok: u64,
    pub errors: u64,
    /// Answers by status (transport errors count under 0).
    pub statuses: BTreeMap<u16, u64>,
    pub requests_per_s: f64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    /// First few error messages, for the report.
    pub sample_errors: Vec<String>,
    /// Per interval, when asked for.
    pub timeline: Vec<Interval>,
    /// Resident memory growth of the server from the end of the first tenth of the run (warm-up)
    /// to the end, as a fraction; None without a timeline or without /metrics.
    pub rss_growth_after_warmup: Option<f64>,
}

/// The server's resident memory, from its /metrics.
async fn server_rss(addr: SocketAddr, api_key: Option<&str>) -> Option<u64> {
    let mut c = Client::connect(addr).await.ok()?;
    let auth = api_key.map(|k| format!("Bearer {k}"));
    let headers: Vec<(&str, &str)> = auth.as_deref().map(|a| vec![("authorization", a)]).unwrap_or_default();
    let a = c.request("GET", "/metrics", &headers, Bytes::new()).await.ok()?;
    a.text().lines().find_map(|l| l.strip_prefix("process_resident_memory_bytes ")).and_then(|v| v.trim().parse::<f64>().ok()).map(|v| v as u64)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    vpr_core::stats::nearest_rank(sorted, p)
}

/// Runs the load test. Each client stops issuing requests at `duration` (a request in flight
/// then still completes, bounded by the server's request timeout).
pub async fn run(cfg: LoadConfig) -> Result<LoadReport> {
    let started = Instant::now();
    let end = started + cfg.duration;
    let sent = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let path = format!("/v1/locate?top={}", cfg.top);
    // The memory sampler: the server's RSS at the end of every interval.
    let sampler = cfg.interval.map(|every| {
        let (addr, key) = (cfg.addr, cfg.api_key.clone());
        tokio::spawn(async move {
            let mut samples = Vec::new();
            let mut k = 1u32;
            while started + every * k <= end + every / 2 {
                tokio::time::sleep_until((started + every * k).into()).await;
                samples.push((started.elapsed().as_secs_f64(), server_rss(addr, key.as_deref()).await));
                k += 1;
            }
            samples
        })
    });
    let mut tasks = Vec::new();
    for _ in 0..cfg.clients.max(1) {
        let (cfg, sent, path) = (cfg.clone(), sent.clone(), path.clone());
        tasks.push(tokio::spawn(async move {
            // (seconds from the start at the answer, ms, status) of every request: the latencies
            // and the timeline come from it.
            let mut log: Vec<(f64, f64, u16)> = Vec::new();
            let mut statuses: BTreeMap<u16, u64> = BTreeMap::new();
            let mut errors: Vec<String> = Vec::new();
            let mut client: Option<Client> = None;
            let auth = cfg.api_key.as_ref().map(|k| format!("Bearer {k}"));
            while Instant::now() < end && sent.fetch_add(1, std::sync::atomic::Ordering::Relaxed) < cfg.max_requests {
                let t = Instant::now();
                if client.is_none() {
                    match Client::connect(cfg.addr).await {
                        Ok(c) => client = Some(c),
                        Err(e) => {
                            *statuses.entry(0).or_default() += 1;
                            errors.push(format!("{e:#}"));
                            tokio::time::sleep(Duration::from_millis(50)).await;
                            continue;
                        }
                    }
                }
                let c = client.as_mut().expect("connected above");
                let mut headers = vec![("content-type", cfg.content_type.as_str())];
                if let Some(a) = &auth {
                    headers.push(("authorization", a.as_str()));
                }
                let r = c.request("POST", &path, &headers, cfg.body.clone()).await;
                let ms = t.elapsed().as_secs_f64() * 1e3;
                log.push((started.elapsed().as_secs_f64(), ms, r.as_ref().map_or(0, |a| a.status)));
                match r {
                    Ok(a) => {
                        *statuses.entry(a.status).or_default() += 1;
                        if a.status != 200 {
                            errors.push(format!("HTTP {}: {}", a.status, a.text()));
                        }
                    }
                    Err(e) => {
                        *statuses.entry(0).or_default() += 1;
                        errors.push(format!("{e:#}"));
                        client = None;
                    }
                }
            }
            (statuses, errors, log)
        }));
    }
    let mut statuses: BTreeMap<u16, u64> = BTreeMap::new();
    let mut errors = Vec::new();
    let mut log = Vec::new();
    for t in tasks {
        let (s, e, g) = t.await?;
        log.extend(g);
        for (k, v) in s {
            *statuses.entry(k).or_default() += v;
        }
        errors.extend(e);
    }
    let seconds = started.elapsed().as_secs_f64();
    let mut lat: Vec<f64> = log.iter().filter(|r| r.2 == 200).map(|r| r.1).collect();
    lat.sort_by(f64::total_cmp);
    let samples = match sampler {
        Some(h) => h.await?,
        None => Vec::new(),
    };
    let timeline = match cfg.interval {
        Some(every) => timeline(&log, every.as_secs_f64(), &samples),
        None => Vec::new(),
    };
    let rss_growth_after_warmup = rss_growth(&timeline);
    let requests: u64 = statuses.values().sum();
    let ok = statuses.get(&200).copied().unwrap_or(0);
    let n_err = errors.len() as u64;
    errors.truncate(5);
    Ok(LoadReport {
        clients: cfg.clients.max(1),
        seconds,
        requests,
        ok,
        errors: n_err,
        statuses,
        requests_per_s: ok as f64 / seconds,
        p50_ms: percentile(&lat, 50.0),
        p90_ms: percentile(&lat, 90.0),
        p99_ms: percentile(&lat, 99.0),
        max_ms: lat.last().copied().unwrap_or(f64::NAN),
        mean_ms: if lat.is_empty() { f64::NAN } else { lat.iter().sum::<f64>() / lat.len() as f64 },
        sample_errors: errors,
        timeline,
        rss_growth_after_warmup,
    })
}

/// The requests of each interval (by when they were answered) and the RSS sample at its end.
fn timeline(log: &[(f64, f64, u16)], every: f64, samples: &[(f64, Option<u64>)]) -> Vec<Interval> {
    let slot = |t: f64| (t / every) as usize;
    let n = samples.len().max(log.iter().map(|r| slot(r.0) + 1).max().unwrap_or(0));
    // One pass: (requests, latencies of the 200s) per interval.
    let mut per: Vec<(u64, Vec<f64>)> = vec![(0, Vec::new()); n];
    for &(t, ms, status) in log {
        let b = &mut per[slot(t)];
        b.0 += 1;
        if status == 200 {
            b.1.push(ms);
        }
    }
    per.into_iter()
        .enumerate()
        .map(|(k, (requests, mut ms))| {
            ms.sort_by(f64::total_cmp);
            Interval {
                t_s: (k + 1) as f64 * every,
                requests,
                ok: ms.len() as u64,
                p50_ms: percentile(&ms, 50.0),
                p99_ms: percentile(&ms, 99.0),
                rss_bytes: samples.get(k).and_then(|s| s.1),
            }
        })
        .collect()
}

/// RSS growth from the end of the first tenth of the timeline (at least its first interval) to
/// its last sample.
fn rss_growth(t: &[Interval]) -> Option<f64> {
    let rss: Vec<u64> = t.iter().filter_map(|i| i.rss_bytes).collect();
    if rss.len() < 2 {
        return None;
    }
    let warm = rss[(rss.len() / 10).min(rss.len() - 1)] as f64;
    Some((*rss.last()? as f64 - warm) / warm)
}

#[cfg(test)]
mod tests {
    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(super::percentile(&v, 50.0), 50.0);
        assert_eq!(super::percentile(&v, 99.0), 99.0);
        assert_eq!(super::percentile(&v, 100.0), 100.0);
        assert_eq!(super::percentile(&[7.0], 99.0), 7.0);
    }

    #[test]
    fn the_timeline_buckets_requests_by_answer_time() {
        // Four answers in the first second, two in the third (one a 503), none in the second.
        let log = [(0.1, 10.0, 200), (0.5, 20.0, 200), (0.7, 30.0, 200), (0.9, 40.0, 200), (2.2, 5.0, 200), (2.4, 1.0, 503)];
        let rss = [(1.0, Some(100)), (2.0, Some(110)), (3.0, Some(121))];
        let t = super::timeline(&log, 1.0, &rss);
        assert_eq!(t.len(), 3);
        assert_eq!((t[0].requests, t[0].ok, t[0].p50_ms, t[0].p99_ms, t[0].rss_bytes), (4, 4, 20.0, 40.0, Some(100)));
        assert_eq!((t[1].requests, t[1].ok), (0, 0));
        assert_eq!((t[2].requests, t[2].ok, t[2].p50_ms), (2, 1, 5.0));
        assert!((super::rss_growth(&t).unwrap() - 0.21).abs() < 1e-9);
    }
}
