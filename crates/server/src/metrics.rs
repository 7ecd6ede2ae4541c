//! Prometheus text exposition (format 0.0.4) of what the service did: requests by route and status,
//! a latency histogram per route, errors by kind, the work queue, and per-stage locate timings.
//!
//! Hand-written rather than a metrics crate: a few counters and histograms behind one mutex are
//! enough at the request rates a CPU-bound locator can sustain (tens per second), and the text
//! format is simple and stable.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// Upper bounds (seconds) of the latency buckets: from a cached thumbnail (~1 ms) to a locate
/// of a large photo on a busy CPU (seconds).
pub const LATENCY_BUCKETS: &[f64] =
    &[0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0];

#[derive(Clone, Debug, Default)]
struct Histogram {
    /// Non-cumulative counts per bucket; the last slot is +Inf.
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn observe(&mut self, v: f64) {
        if self.counts.is_empty() {
            self.counts = vec![0; LATENCY_BUCKETS.len() + 1];
        }
        let i = LATENCY_BUCKETS.iter().position(|&b| v <= b).unwrap_or(LATENCY_BUCKETS.len());
        self.counts[i] += 1;
        self.sum += v;
        self.count += 1;
    }

    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        let mut cum = 0u64;
        for (i, b) in LATENCY_BUCKETS.iter().enumerate() {
            cum += self.counts.get(i).copied().unwrap_or(0);
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {cum}");
        }
        let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}", self.count);
        let braces = if labels.is_empty() { String::new() } else { format!("{{{labels}}}") };
        let _ = writeln!(out, "{name}_sum{braces} {}", self.sum);
        let _ = writeln!(out, "{name}_count{braces} {}", self.count);
    }
}

#[derive(Default)]
struct Inner {
    requests: BTreeMap<(String, String, u16), u64>,
    latency: BTreeMap<String, Histogram>,
    errors: BTreeMap<(String, &'static str), u64>,
    stages: BTreeMap<String, Histogram>,
    queue_wait: Histogram,
    thumb_cache: (u64, u64),
}

/// The service's metrics; cheap to update from any task.
pub struct HttpMetrics {
    started: Instant,
    inner: Mutex<Inner>,
    /// Locate requests admitted and not yet answered (waiting for a worker or running).
    pub admitted: AtomicI64,
    /// Locate jobs running on a worker right now.
    pub running: AtomicI64,
}

impl Default for HttpMetrics {
    fn default() -> Self {
        HttpMetrics { started: Instant::now(), inner: Mutex::default(), admitted: AtomicI64::new(0), running: AtomicI64::new(0) }
    }
}

/// Label values are route templates, methods and fixed codes, but escape anyway so a future
/// caller cannot break the exposition format.
fn esc(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

impl HttpMetrics {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves plain counters behind: still usable.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// One answered request. `route` is the route template (never the raw path: ids would make
    /// the label set unbounded).
    pub fn record_request(&self, route: &str, method: &str, status: u16, seconds: f64, error: Option<&'static str>) {
        let mut g = self.lock();
        *g.requests.entry((route.to_string(), method.to_string(), status)).or_default() += 1;
        g.latency.entry(route.to_string()).or_default().observe(seconds);
        if let Some(kind) = error {
            *g.errors.entry((route.to_string(), kind)).or_default() += 1;
        }
    }

    /// Time a locate job spent waiting for a free worker.
    pub fn record_queue_wait(&self, seconds: f64) {
        self.lock().queue_wait.observe(seconds);
    }

    /// Seconds spent in one stage of a locate job (decode, features, pool, search, total).
    pub fn record_stage(&self, stage: &str, seconds: f64) {
        self.lock().stages.entry(stage.to_string()).or_default().observe(seconds);
    }

    pub fn record_thumb(&self, hit: bool) {
        let mut g = self.lock();
        if hit {
            g.thumb_cache.0 += 1;
        } else {
            g.thumb_cache.1 += 1;
        }
    }

    /// Total requests answered so far (all routes), for tests and /healthz.
    pub fn total_requests(&self) -> u64 {
        self.lock().requests.values().sum()
    }

    /// The Prometheus text exposition. `items` is the database size, `workers`/`queue` the limits.
    pub fn render(&self, items: usize, workers: usize, queue: usize) -> String {
        let g = self.lock();
        let mut o = String::new();
        o.push_str("# HELP vpr_http_requests_total HTTP requests answered, by route template, method and status.\n");
        o.push_str("# TYPE vpr_http_requests_total counter\n");
        for ((route, method, status), n) in &g.requests {
            let _ = writeln!(
                o,
                "vpr_http_requests_total{{route=\"{}\",method=\"{}\",status=\"{status}\"}} {n}",
                esc(route),
                esc(method)
            );
        }
        o.push_str("# HELP vpr_http_request_duration_seconds Time from request to response, by route template.\n");
        o.push_str("# TYPE vpr_http_request_duration_seconds histogram\n");
        for (route, h) in &g.latency {
            h.render(&mut o, "vpr_http_request_duration_seconds", &format!("route=\"{}\"", esc(route)));
        }
        o.push_str("# HELP vpr_http_errors_total Requests answered with an error, by route template and error code.\n");
        o.push_str("# TYPE vpr_http_errors_total counter\n");
        for ((route, kind), n) in &g.errors {
            let _ = writeln!(o, "vpr_http_errors_total{{route=\"{}\",code=\"{kind}\"}} {n}", esc(route));
        }
        o.push_str("# HELP vpr_locate_stage_seconds Time spent in each stage of a locate job.\n");
        o.push_str("# TYPE vpr_locate_stage_seconds histogram\n");
        for (stage, h) in &g.stages {
            h.render(&mut o, "vpr_locate_stage_seconds", &format!("stage=\"{}\"", esc(stage)));
        }
        o.push_str("# HELP vpr_locate_queue_wait_seconds Time a locate job waited for a free worker.\n");
        o.push_str("# TYPE vpr_locate_queue_wait_seconds histogram\n");
        g.queue_wait.render(&mut o, "vpr_locate_queue_wait_seconds", "");
        o.push_str("# HELP vpr_thumbnail_cache_total Thumbnail requests served from the cache (hit) or rendered (miss).\n");
        o.push_str("# TYPE vpr_thumbnail_cache_total counter\n");
        let _ = writeln!(o, "vpr_thumbnail_cache_total{{result=\"hit\"}} {}", g.thumb_cache.0);
        let _ = writeln!(o, "vpr_thumbnail_cache_total{{result=\"miss\"}} {}", g.thumb_cache.1);
        drop(g);
        let gauges: [(&str, &str, f64); 6] = [
            ("vpr_locate_admitted", "Locate requests waiting for a worker or running.", self.admitted.load(Ordering::Relaxed) as f64),
            ("vpr_locate_running", "Locate jobs running on a worker.", self.running.load(Ordering::Relaxed) as f64),
            ("vpr_locate_workers", "Locate jobs that may run at once.", workers as f64),
            ("vpr_locate_queue_limit", "Locate requests that may wait for a worker; more are refused with 503.", queue as f64),
            ("vpr_index_items", "Database images in the loaded index.", items as f64),
            ("vpr_uptime_seconds", "Seconds since the service started.", self.started.elapsed().as_secs_f64()),
        ];
        for (name, help, v) in gauges {
            let _ = writeln!(o, "# HELP {name} {help}\n# TYPE {name} gauge\n{name} {v}");
        }
        // The Prometheus client libraries' standard name, so dashboards and `vpr serve load`
        // (which samples it over a soak) read it as they read any service's.
        if let Some(rss) = vpr_core::memory::resident_bytes() {
            let _ = writeln!(o, "# HELP process_resident_memory_bytes Resident memory size in bytes.\n# TYPE process_resident_memory_bytes gauge\nprocess_resident_memory_bytes {rss}");
        }
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_is_cumulative_and_counts_everything() {
        let m = HttpMetrics::default();
        m.record_request("/v1/locate", "POST", 200, 0.003, None);
        m.record_request("/v1/locate", "POST", 200, 0.2, None);
        m.record_request("/v1/locate", "POST", 413, 100.0, Some("too_large"));
        let t = m.render(17, 2, 8);
        assert!(t.contains("vpr_http_requests_total{route=\"/v1/locate\",method=\"POST\",status=\"200\"} 2"), "{t}");
        assert!(t.contains("vpr_http_request_duration_seconds_bucket{route=\"/v1/locate\",le=\"0.005\"} 1"), "{t}");
        assert!(t.contains("vpr_http_request_duration_seconds_bucket{route=\"/v1/locate\",le=\"0.25\"} 2"), "{t}");
        assert!(t.contains("vpr_http_request_duration_seconds_bucket{route=\"/v1/locate\",le=\"+Inf\"} 3"), "{t}");
        assert!(t.contains("vpr_http_request_duration_seconds_count{route=\"/v1/locate\"} 3"), "{t}");
        assert!(t.contains("vpr_http_errors_total{route=\"/v1/locate\",code=\"too_large\"} 1"), "{t}");
        assert!(t.contains("vpr_index_items 17"), "{t}");
        let rss: f64 = t.lines().find_map(|l| l.strip_prefix("process_resident_memory_bytes ")).unwrap().parse().unwrap();
        assert!(rss > 1e6, "{t}");
        assert_eq!(m.total_requests(), 3);
    }
}
