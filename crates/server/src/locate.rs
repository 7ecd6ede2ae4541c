//! `POST /v1/locate`: admission, the blocking locate job under the request deadline, the answer.

use axum::body::Body;
use axum::extract::{RawQuery, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;
use vpr_core::Estimate;

use crate::app::App;
use crate::error::{ApiError, ErrorCode};
use crate::images::{geo, item_out, query_params, ItemOut};
use crate::metrics::HttpMetrics;
use crate::upload::{classify, drain_cap, from_multipart, read_body, too_large, Upload};

/// Keeps the admission count honest: held by the request and by its job, released when both end
/// (a timed-out request's job still runs and still occupies its place).
struct Admitted(Arc<App>);

impl Drop for Admitted {
    fn drop(&mut self) {
        self.0.metrics.admitted.fetch_sub(1, Ordering::AcqRel);
    }
}

fn parse_top(v: &str, max: usize) -> Result<usize, ApiError> {
    match v.trim().parse::<usize>() {
        Ok(n) if (1..=max).contains(&n) => Ok(n),
        _ => Err(ApiError::new(ErrorCode::BadRequest, format!("top must be a whole number in 1..={max}, not {v:?}"))),
    }
}


#[derive(Serialize)]
struct MatchOut<'a> {
    rank: usize,
    #[serde(flatten)]
    item: ItemOut<'a>,
    score: f32,
    /// Metres from the estimate, when both have a position.
    #[serde(skip_serializing_if = "Option::is_none")]
    distance_m: Option<f64>,
}

#[derive(Serialize)]
struct QueryOut {
    width: u32,
    height: u32,
    bytes: usize,
    /// Where the photo says it was taken (its EXIF GPS), when it carries a fix: the truth the
    /// estimate can be checked against.
    #[serde(skip_serializing_if = "Option::is_none")]
    gps: Option<GpsOut>,
}

#[derive(Serialize)]
struct GpsOut {
    lat: f64,
    lon: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    heading_deg: Option<f64>,
    /// Metres from the GPS position to the estimate / to the top match.
    #[serde(skip_serializing_if = "Option::is_none")]
    estimate_error_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    top1_error_m: Option<f64>,
}

#[derive(Serialize)]
struct LocateOut<'a> {
    query: QueryOut,
    top: usize,
    estimate: Option<Estimate>,
    matches: Vec<MatchOut<'a>>,
    timings_ms: BTreeMap<String, f64>,
}

pub(crate) async fn locate(State(app): State<Arc<App>>, headers: HeaderMap, RawQuery(q): RawQuery, body: Body) -> Result<Response, ApiError> {
    let started = Instant::now();
    let deadline = tokio::time::Instant::now() + app.cfg.request_timeout;
    let mut top = app.cfg.default_top;
    for (k, v) in query_params(&q) {
        if k == "top" {
            top = parse_top(&v, app.cfg.max_top)?;
        }
    }
    let form = classify(&headers)?;
    let limit = app.cfg.max_upload_bytes;
    // Multipart adds a little framing around the file; allow for it in the body limit.
    let body_limit = if matches!(form, Upload::Multipart(_)) { limit + (64 << 10) } else { limit };
    if let Some(len) = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok()) {
        if len > drain_cap(body_limit) as u64 {
            // Far too big to be worth draining: answer now.
            return Err(too_large(limit, Some(len as usize)));
        }
    }
    let raw = read_body(body, body_limit, deadline).await?;
    let bytes = match form {
        Upload::Raw => raw,
        Upload::Multipart(boundary) => {
            let (img, t) = from_multipart(raw, boundary, limit).await?;
            if let Some(t) = t {
                top = parse_top(&t, app.cfg.max_top)?;
            }
            img
        }
    };
    if bytes.len() > limit {
        return Err(too_large(limit, Some(bytes.len())));
    }
    if bytes.is_empty() {
        return Err(ApiError::new(ErrorCode::BadImage, "empty upload: the request carries no image bytes"));
    }

    // Admission: refuse at once when workers and queue are full, rather than letting waiting
    // requests (each holding an upload in memory) grow without bound.
    let cap = (app.cfg.workers + app.cfg.queue) as i64;
    if app.metrics.admitted.fetch_add(1, Ordering::AcqRel) >= cap {
        app.metrics.admitted.fetch_sub(1, Ordering::AcqRel);
        return Err(ApiError::new(
            ErrorCode::Overloaded,
            format!("the server is busy ({} running, {} waiting); try again shortly", app.cfg.workers, app.cfg.queue),
        ));
    }
    let admitted = Arc::new(Admitted(app.clone()));
    let wait = Instant::now();
    let permit = match tokio::time::timeout_at(deadline, app.work.clone().acquire_owned()).await {
        Err(_) => return Err(ApiError::new(ErrorCode::Timeout, format!("no worker became free within the request timeout of {:?}", app.cfg.request_timeout))),
        Ok(Err(_)) => return Err(ApiError::new(ErrorCode::Internal, "shutting down")),
        Ok(Ok(p)) => p,
    };
    let queue_s = wait.elapsed().as_secs_f64();
    app.metrics.record_queue_wait(queue_s);

    let job_app = app.clone();
    // One engine for the whole request, even if a reload swaps another in meanwhile.
    let job_snap = app.snap();
    let job_admitted = admitted.clone();
    let n_bytes = bytes.len();
    let job = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        let _admitted = job_admitted;
        job_app.metrics.running.fetch_add(1, Ordering::AcqRel);
        struct Running<'a>(&'a HttpMetrics);
        impl Drop for Running<'_> {
            fn drop(&mut self) {
                self.0.running.fetch_sub(1, Ordering::AcqRel);
            }
        }
        let _running = Running(&job_app.metrics);
        let t = Instant::now();
        let img = vpr_data::image_io::decode_rgb(&bytes, job_app.cfg.image_limits)
            .map_err(|p| ApiError::new(ErrorCode::BadImage, format!("cannot use the uploaded image: {p}")))?;
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        let dims = img.dimensions();
        // The upload's own GPS, if its camera wrote one (a broken EXIF block is no error here:
        // the photo decoded, and the GPS is only a check of the answer).
        let gps = vpr_data::exif::read_image_bytes(&bytes)
            .ok()
            .flatten()
            .and_then(|g| g.position().filter(|(la, lo)| la.is_finite() && lo.is_finite() && !(*la == 0.0 && *lo == 0.0)).map(|(la, lo)| (la, lo, g.heading_deg)));
        let out = job_snap.svc.locate(&img, top).map_err(|e| ApiError::new(ErrorCode::Internal, format!("locate failed: {e:#}")))?;
        Ok::<_, ApiError>((out, dims, decode_ms, gps))
    });
    let (out, (w, h), decode_ms, gps) = match tokio::time::timeout_at(deadline, job).await {
        Err(_) => {
            return Err(ApiError::new(ErrorCode::Timeout, format!("the query did not finish within the request timeout of {:?}", app.cfg.request_timeout)))
        }
        Ok(Err(e)) => {
            let what = if e.is_panic() { "the locate job panicked" } else { "the locate job was cancelled" };
            tracing::warn!("{what}: {e}");
            return Err(ApiError::new(ErrorCode::Internal, what));
        }
        Ok(Ok(r)) => r?,
    };
    drop(admitted);

    let mut timings = out.timings_ms.clone();
    timings.insert("queue".into(), queue_s * 1e3);
    timings.insert("decode".into(), decode_ms);
    timings.insert("request".into(), started.elapsed().as_secs_f64() * 1e3);
    for (stage, ms) in &timings {
        app.metrics.record_stage(stage, ms / 1e3);
    }
    let est = out.estimate.clone();
    let matches: Vec<MatchOut> = out
        .matches
        .iter()
        .map(|m| {
            let distance_m = match (&est, geo(&m.place)) {
                (Some(e), Some((lat, lon))) => Some(vpr_geo::haversine(e.lat, e.lon, lat, lon)),
                _ => None,
            };
            MatchOut { rank: m.rank, item: item_out(m.ordinal as usize, &m.place), score: m.score, distance_m }
        })
        .collect();
    let gps = gps.map(|(lat, lon, heading_deg)| GpsOut {
        lat,
        lon,
        heading_deg,
        estimate_error_m: est.as_ref().map(|e| vpr_geo::haversine(lat, lon, e.lat, e.lon)),
        top1_error_m: out.matches.first().and_then(|m| geo(&m.place)).map(|(la, lo)| vpr_geo::haversine(lat, lon, la, lo)),
    });
    let body = LocateOut { query: QueryOut { width: w, height: h, bytes: n_bytes, gps }, top, estimate: est, matches, timings_ms: timings };
    Ok(Json(body).into_response())
}

