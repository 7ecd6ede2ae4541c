//! Load test over loopback: `vpr serve load` runs 32 concurrent clients (one keep-alive connection
//! each, back-to-back requests) against `vpr serve` on the small real index for 60 s, then stops
//! by itself; it must report 0 errors. `VPR_LOAD_SECONDS` and `VPR_LOAD_CLIENTS` change the run.
//! Its report (requests/s, p50/p90/p99, and a timeline every 10 s: requests, p50/p99, the
//! server's resident memory) is printed and written to target/tmp/serve-load.json, the timeline
//! drawn into target/tmp/serve-load/{latency,memory}.png. The 10-minute soak is the same command
//! against a release build (`VPR_LOAD_SECONDS=600`).

mod common;

use common::server::Server;
use std::time::{Duration, Instant};

fn env_or(name: &str, default: f64) -> f64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

#[test]
fn thirty_two_clients_for_a_minute_without_errors() {
    let seconds = env_or("VPR_LOAD_SECONDS", 60.0);
    let clients = env_or("VPR_LOAD_CLIENTS", 32.0) as usize;
    // The queue holds every client, so none is refused; a closed loop of 32 clients on one
    // CPU-bound worker pool waits about 32 service times per request, hence the long timeout.
    let queue = clients.to_string();
    let mut srv = Server::start(&["--workers", "2", "--threads", "1", "--queue", &queue, "--timeout-s", "300"]);
    let tmp = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let photo = tmp.join("serve-load-query.jpg");
    std::fs::write(&photo, common::server::tokyo_query_jpeg(1024)).unwrap();
    let report = tmp.join("serve-load.json");

    let t = Instant::now();
    let o = common::vpr()
        .args(["serve", "load"])
        .arg(&photo)
        .args(["--addr", &srv.addr.to_string(), "--clients", &clients.to_string(), "--duration-s", &seconds.to_string()])
        .arg("--json")
        .arg(&report)
        .args(["--interval-s", &(seconds / 6.0).max(1.0).to_string(), "--plot"])
        .arg(tmp.join("serve-load"))
        .output()
        .unwrap();
    let out = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    println!("{out}");
    assert!(o.status.success(), "{out}\nserver log:\n{}", srv.log.lock().unwrap());
    // It stops by itself: the duration plus at most the requests then in flight.
    assert!(t.elapsed() < Duration::from_secs_f64(seconds + 120.0), "took {:?}", t.elapsed());

    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r["errors"], 0, "{r}");
    assert_eq!(r["clients"].as_u64(), Some(clients as u64));
    assert!(r["ok"].as_u64().unwrap() >= clients as u64, "every client got answers: {r}");
    assert_eq!(r["ok"], r["requests"]);
    let (p50, p99) = (r["p50_ms"].as_f64().unwrap(), r["p99_ms"].as_f64().unwrap());
    assert!(p50 > 0.0 && p99 >= p50, "{r}");
    assert!(srv.alive());
    // The timeline: every answered request in one interval, the server's memory sampled at each.
    let tl = r["timeline"].as_array().unwrap();
    assert!(tl.len() >= 6, "{r}");
    assert_eq!(tl.iter().map(|i| i["requests"].as_u64().unwrap()).sum::<u64>(), r["requests"].as_u64().unwrap(), "{r}");
    assert!(tl.iter().take(6).all(|i| i["rss_bytes"].as_u64().is_some_and(|b| b > 10_000_000)), "{r}");
    assert!(r["rss_growth_after_warmup"].as_f64().is_some(), "{r}");
    for f in ["latency.png", "memory.png"] {
        let img = image::open(tmp.join("serve-load").join(f)).unwrap();
        assert!(img.width() > 300, "{f}");
    }

    // The server counted the same requests.
    let m = vpr_server::client::blocking_request(srv.addr, "GET", "/metrics", &[], Vec::new()).unwrap().text();
    let line = format!("vpr_http_requests_total{{route=\"/v1/locate\",method=\"POST\",status=\"200\"}} {}", r["ok"]);
    assert!(m.contains(&line), "{line} in\n{m}");
}
