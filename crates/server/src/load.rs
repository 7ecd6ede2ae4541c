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
    let mut tasks = Vec::new();
    for _ in 0..cfg.clients.max(1) {
        let (cfg, sent, path) = (cfg.clone(), sent.clone(), path.clone());
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut statuses: BTreeMap<u16, u64> = BTreeMap::new();
            let mut errors: Vec<String> = Vec::new();
            let mut client: Option<Client> = None;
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
                let r = c.request("POST", &path, &[("content-type", cfg.content_type.as_str())], cfg.body.clone()).await;
                let ms = t.elapsed().as_secs_f64() * 1e3;
                match r {
                    Ok(a) => {
                        *statuses.entry(a.status).or_default() += 1;
                        if a.status == 200 {
                            lat.push(ms);
                        } else {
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
            (lat, statuses, errors)
        }));
    }
    let mut lat = Vec::new();
    let mut statuses: BTreeMap<u16, u64> = BTreeMap::new();
    let mut errors = Vec::new();
    for t in tasks {
        let (l, s, e) = t.await?;
        lat.extend(l);
        for (k, v) in s {
            *statuses.entry(k).or_default() += v;
        }
        errors.extend(e);
    }
    let seconds = started.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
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
    })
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
}
