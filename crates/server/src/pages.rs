//! The web page, health, metrics and the answers for unknown routes.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::Json;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use crate::app::App;
use crate::error::{ApiError, ErrorCode};

/// The web page, embedded so the binary is the whole deployment.
const PAGE: &str = include_str!("../web/index.html");

pub(crate) async fn page() -> Response {
    (
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CACHE_CONTROL, "no-cache"),
            // Everything the page needs is inline or from this origin; blob: for the local preview.
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; script-src 'self' 'unsafe-inline'",
            ),
        ],
        Html(PAGE),
    )
        .into_response()
}

pub(crate) async fn not_found() -> ApiError {
    ApiError::new(ErrorCode::NotFound, "no such route; see GET / for the page and /v1/locate, /v1/items, /v1/map, /v1/map/points, /v1/images/{id}, /healthz, /metrics")
}

pub(crate) async fn method_not_allowed() -> Response {
    let mut r = ApiError::new(ErrorCode::BadRequest, "method not allowed on this route").into_response();
    *r.status_mut() = StatusCode::METHOD_NOT_ALLOWED;
    r
}

pub(crate) async fn healthz(State(app): State<Arc<App>>) -> Json<serde_json::Value> {
    let snap = app.snap();
    Json(serde_json::json!({
        "status": "ok",
        "items": snap.items.len(),
        "workers": app.cfg.workers,
        "queue": app.cfg.queue,
        "running": app.metrics.running.load(Ordering::Relaxed),
        "admitted": app.metrics.admitted.load(Ordering::Relaxed),
        "requests": app.metrics.total_requests(),
        "engine": snap.svc.info(),
    }))
}

pub(crate) async fn metrics_text(State(app): State<Arc<App>>) -> Response {
    let body = app.metrics.render(app.snap().items.len(), app.cfg.workers, app.cfg.queue);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], body).into_response()
}

