//! The router, its shared state and the middleware every request passes through.

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::Semaphore;
use vpr_core::Place;

use crate::error::{ApiError, ErrorCode};
use crate::metrics::HttpMetrics;
use crate::thumbs::ThumbCache;
use crate::{images, locate, pages, Config, LocateService};

pub(crate) struct App {
    pub(crate) svc: Arc<dyn LocateService>,
    pub(crate) items: Vec<Place>,
    pub(crate) by_id: HashMap<String, usize>,
    pub(crate) cfg: Config,
    pub(crate) metrics: HttpMetrics,
    pub(crate) work: Arc<Semaphore>,
    pub(crate) thumb_work: Arc<Semaphore>,
    pub(crate) thumbs: ThumbCache,
}

/// The service's router. `svc` is shared by every request.
pub fn router(svc: Arc<dyn LocateService>, cfg: Config) -> Router {
    let items = svc.items();
    let mut by_id = HashMap::with_capacity(items.len());
    for (i, it) in items.iter().enumerate() {
        // The first of duplicate ids wins, so an id always names one image.
        by_id.entry(it.id.clone()).or_insert(i);
    }
    let cfg = Config { workers: cfg.workers.max(1), ..cfg };
    let app = Arc::new(App {
        svc,
        items,
        by_id,
        work: Arc::new(Semaphore::new(cfg.workers)),
        // Thumbnails decode full database images: bounded like locate work, but separately, so
        // a page of thumbnails never waits behind queries (nor starves them of more than 1 core).
        thumb_work: Arc::new(Semaphore::new(2)),
        thumbs: ThumbCache::new(cfg.thumb_cache_bytes),
        cfg,
        metrics: HttpMetrics::default(),
    });
    Router::new()
        .route("/", get(pages::page))
        .route("/index.html", get(pages::page))
        .route("/healthz", get(pages::healthz))
        .route("/metrics", get(pages::metrics_text))
        .route("/v1/locate", post(locate::locate))
        .route("/v1/items", get(images::items_list))
        .route("/v1/images/{id}", get(images::image_file))
        .route("/v1/images/{id}/thumbnail", get(images::thumbnail))
        .fallback(pages::not_found)
        .method_not_allowed_fallback(pages::method_not_allowed)
        .layer(middleware::from_fn_with_state(app.clone(), track))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(panic_response))
        .with_state(app)
}

/// Serves `router` on `listener` until `shutdown` completes, then finishes in-flight requests.
pub async fn serve(
    listener: tokio::net::TcpListener,
    router: Router,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    axum::serve(listener, router).with_graceful_shutdown(shutdown).await
}

/// A panic in a handler becomes a 500 JSON answer; the process and other requests go on.
fn panic_response(err: Box<dyn std::any::Any + Send + 'static>) -> Response {
    let what = err
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| err.downcast_ref::<&str>().copied())
        .unwrap_or("unknown panic");
    ApiError::new(ErrorCode::Internal, format!("internal error: {what}")).into_response()
}

/// Counts every answer by route template, status and error code, and times it.
async fn track(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |m| m.as_str().to_string());
    let method = req.method().as_str().to_string();
    let t = Instant::now();
    let mut resp = next.run(req).await;
    let kind = resp.extensions().get::<ErrorCode>().map(|k| k.code());
    app.metrics.record_request(&route, &method, resp.status().as_u16(), t.elapsed().as_secs_f64(), kind);
    // Answers are data, never to be sniffed into something executable.
    resp.headers_mut().insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    resp
}

