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
use crate::map::MapPoints;
use crate::{images, locate, map, pages, Config, LocateService};

/// What a reload replaces: the engine and the database it answers from, swapped as one so a
/// request never mixes an old ordinal with a new list.
pub(crate) struct Snapshot {
    pub(crate) svc: Arc<dyn LocateService>,
    pub(crate) items: Vec<Place>,
    pub(crate) by_id: HashMap<String, usize>,
    pub(crate) map: MapPoints,
    /// Images with a latitude/longitude, and with a frame number (counted once, not per request).
    pub(crate) with_position: usize,
    pub(crate) with_frame: usize,
}

impl Snapshot {
    fn new(svc: Arc<dyn LocateService>) -> Snapshot {
        let items = svc.items();
        let mut by_id = HashMap::with_capacity(items.len());
        for (i, it) in items.iter().enumerate() {
            // The first of duplicate ids wins, so an id always names one image.
            by_id.entry(it.id.clone()).or_insert(i);
        }
        let with_position = items.iter().filter(|it| it.lat_lon().is_some()).count();
        let with_frame = items.iter().filter(|it| it.frame.is_some()).count();
        Snapshot { map: MapPoints::new(&items), svc, items, by_id, with_position, with_frame }
    }
}

pub(crate) struct App {
    snap: std::sync::RwLock<Arc<Snapshot>>,
    pub(crate) cfg: Config,
    pub(crate) metrics: HttpMetrics,
    pub(crate) work: Arc<Semaphore>,
    pub(crate) thumb_work: Arc<Semaphore>,
    pub(crate) thumbs: ThumbCache,
    /// The page's Content-Security-Policy (it names the tile server, when there is one).
    pub(crate) csp: HeaderValue,
}

impl App {
    /// The engine and database a request works with, from start to end.
    pub(crate) fn snap(&self) -> Arc<Snapshot> {
        self.snap.read().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

/// Swaps a new engine (e.g. the index reopened after `vpr index add`) into a running service:
/// requests already running finish with the old one, later ones use the new one; nothing is
/// refused meanwhile.
#[derive(Clone)]
pub struct Reloader(Arc<App>);

impl Reloader {
    /// Builds the new database view (ids, map) and swaps it in; returns the new image count.
    pub fn swap(&self, svc: Arc<dyn LocateService>) -> usize {
        let snap = Arc::new(Snapshot::new(svc));
        let n = snap.items.len();
        *self.0.snap.write().unwrap_or_else(|e| e.into_inner()) = snap;
        // Thumbnails are cached by ordinal: a rebuilt index may number its images differently.
        self.0.thumbs.clear();
        n
    }
}

/// The service's router. `svc` is shared by every request.
pub fn router(svc: Arc<dyn LocateService>, cfg: Config) -> Router {
    router_with_reload(svc, cfg).0
}

/// The router and a [`Reloader`] that swaps another engine into it while it serves.
pub fn router_with_reload(svc: Arc<dyn LocateService>, cfg: Config) -> (Router, Reloader) {
    let cfg = Config { workers: cfg.workers.max(1), ..cfg };
    let csp = page_csp(cfg.tile_url.as_deref());
    let app = Arc::new(App {
        snap: std::sync::RwLock::new(Arc::new(Snapshot::new(svc))),
        csp,
        work: Arc::new(Semaphore::new(cfg.workers)),
        // Thumbnails decode full database images: bounded like locate work, but separately, so
        // a page of thumbnails never waits behind queries (nor starves them of more than 1 core).
        thumb_work: Arc::new(Semaphore::new(2)),
        thumbs: ThumbCache::new(cfg.thumb_cache_bytes),
        cfg,
        metrics: HttpMetrics::default(),
    });
    let router = Router::new()
        .route("/", get(pages::page))
        .route("/index.html", get(pages::page))
        .route("/healthz", get(pages::healthz))
        .route("/metrics", get(pages::metrics_text))
        .route("/v1/locate", post(locate::locate))
        .route("/v1/items", get(images::items_list))
        .route("/v1/map", get(map::summary))
        .route("/v1/map/points", get(map::points))
        .route("/v1/images/{id}", get(images::image_file))
        .route("/v1/images/{id}/thumbnail", get(images::thumbnail))
        .fallback(pages::not_found)
        .method_not_allowed_fallback(pages::method_not_allowed)
        .layer(middleware::from_fn_with_state(app.clone(), track))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(panic_response))
        .with_state(app.clone());
    (router, Reloader(app))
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

/// The page's Content-Security-Policy: everything from this origin only (the page is one file
/// with its script and style inline; images are database thumbnails or the user's own photo as
/// a blob/data URL), plus map tiles from the one tile server the operator configured; no
/// framing, no form posts elsewhere.
fn page_csp(tile_url: Option<&str>) -> HeaderValue {
    let tiles = tile_url.and_then(crate::api::url_origin).map(|o| format!(" {o}")).unwrap_or_default();
    let csp = format!("default-src 'none'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:{tiles}; connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'");
    // The origin is checked to be plain URL characters (api::url_origin), so this cannot fail.
    HeaderValue::from_str(&csp).unwrap_or(HeaderValue::from_static("default-src 'none'"))
}

/// Request ids: a per-process prefix (start time) and a counter, so ids from two runs of the
/// service do not collide in one log.
static REQUEST_COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
static REQUEST_PREFIX: std::sync::OnceLock<String> = std::sync::OnceLock::new();

/// The client's `x-request-id` when it is a plain token (so a log line cannot be forged with
/// it), else a new one.
fn request_id(req: &Request) -> String {
    let given = req.headers().get("x-request-id").and_then(|v| v.to_str().ok());
    if let Some(id) = given.filter(|v| !v.is_empty() && v.len() <= 64 && v.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_.:".contains(&b))) {
        return id.to_string();
    }
    let prefix = REQUEST_PREFIX.get_or_init(|| {
        let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        format!("{:x}", t & 0xff_ffff)
    });
    format!("{prefix}-{:x}", REQUEST_COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
}

/// Routes open without the API key: the page (it asks for the key) and the health check
/// (orchestrators probe it without secrets; it reveals counts, no data).
const OPEN_ROUTES: [&str; 3] = ["/", "/index.html", "/healthz"];

/// The API key check, when the service has one: a bearer token, an `X-Api-Key` header or the
/// page's cookie, compared in constant time.
fn authorised(app: &App, route: &str, req: &Request) -> Result<(), ApiError> {
    let Some(key) = app.cfg.api_key.as_deref() else { return Ok(()) };
    if OPEN_ROUTES.contains(&route) {
        return Ok(());
    }
    let h = req.headers();
    let text = |name: header::HeaderName| h.get_all(name).into_iter().filter_map(|v| v.to_str().ok()).map(str::to_string).collect::<Vec<_>>();
    let mut given: Vec<String> = Vec::new();
    given.extend(text(header::AUTHORIZATION).iter().filter_map(|v| v.strip_prefix("Bearer ").map(|t| t.trim().to_string())));
    given.extend(text(header::HeaderName::from_static("x-api-key")).into_iter().map(|v| v.trim().to_string()));
    for c in text(header::COOKIE) {
        given.extend(c.split(';').filter_map(|kv| kv.trim().strip_prefix("vpr_api_key=").map(str::to_string)));
    }
    if given.iter().any(|g| same(g.as_bytes(), key.as_bytes())) {
        return Ok(());
    }
    let what = if given.is_empty() { "no API key given" } else { "wrong API key" };
    Err(ApiError::new(ErrorCode::Unauthorized, format!("{what}: this service needs one (Authorization: Bearer KEY, or X-Api-Key: KEY)")))
}

/// Equality whose time does not depend on where the bytes differ.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Counts every answer by route template, status and error code, times it, gives it a request
/// id (the `x-request-id` header of the answer, and every log line about it) and the security
/// headers.
async fn track(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |m| m.as_str().to_string());
    let method = req.method().as_str().to_string();
    let id = request_id(&req);
    let t = Instant::now();
    let mut resp = match authorised(&app, &route, &req) {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    };
    let kind = resp.extensions().get::<ErrorCode>().map(|k| k.code());
    let status = resp.status().as_u16();
    let secs = t.elapsed().as_secs_f64();
    app.metrics.record_request(&route, &method, status, secs, kind);
    if status >= 500 {
        tracing::warn!(target: "vpr_server::access", "request {id}: {method} {route} -> {status} {} in {:.1} ms", kind.unwrap_or(""), secs * 1e3);
    } else {
        tracing::debug!(target: "vpr_server::access", "request {id}: {method} {route} -> {status} in {:.1} ms", secs * 1e3);
    }
    let h = resp.headers_mut();
    if let Ok(v) = HeaderValue::from_str(&id) {
        h.insert("x-request-id", v);
    }
    // Answers are data, never to be sniffed into something executable.
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    h.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    let html = h.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).is_some_and(|v| v.starts_with("text/html"));
    if html {
        h.insert(header::CONTENT_SECURITY_POLICY, app.csp.clone());
    }
    resp
}

