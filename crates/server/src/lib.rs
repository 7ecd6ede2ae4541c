//! The online stage of vpr as a long-running HTTP service: send a photo, get the place.
//!
//! The service is generic over [`LocateService`] (implemented for `vpr_locate::Locator` by the
//! `vpr serve` command), so this crate knows HTTP, limits, metrics and the web page, and nothing
//! about networks or indexes. The locator is loaded once and shared; CPU work (decoding, CNN,
//! search, thumbnails) runs on Tokio's blocking pool behind semaphores, so at most
//! [`Config::workers`] locate jobs run at once, at most [`Config::queue`] more wait, and the rest
//! are refused at once with 503 rather than piling up.
//!
//! Routes:
//! - `GET /` — the web page (self-contained HTML/JS/CSS, no CDN);
//! - `POST /v1/locate[?top=N]` — body: image bytes (`image/jpeg|png|webp`,
//!   `application/octet-stream`) or `multipart/form-data` with an `image` field (and optional `top`);
//! - `GET /v1/items` — the database (ids, positions, image URLs) for the map;
//! - `GET /v1/images/{id}` and `GET /v1/images/{id}/thumbnail[?size=N]` — database images by id
//!   only: a request never names a file, so there is no path to traverse;
//! - `GET /healthz`, `GET /metrics` (Prometheus text).

pub mod client;
pub mod error;
pub mod load;
pub mod metrics;
pub mod thumbs;

use axum::body::{Body, Bytes};
use axum::extract::{Path as UrlPath, RawQuery, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use error::{ApiError, Kind};
use http_body_util::BodyExt;
use metrics::Metrics;
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use thumbs::ThumbCache;
use tokio::sync::Semaphore;
use vpr_data::ImageLimits;

/// The web page, embedded so the binary is the whole deployment.
const PAGE: &str = include_str!("../web/index.html");

/// One database image as the service shows it.
#[derive(Clone, Debug)]
pub struct DbItem {
    pub id: String,
    /// The image file (resolved by the service implementation; never derived from a request).
    pub path: PathBuf,
    pub lat: Option<f64>,
    pub lon: Option<f64>,
    pub heading_deg: Option<f64>,
    /// Frame number, for sequence databases without GPS.
    pub frame: Option<i64>,
}

/// One retrieved database image: which one (by ordinal into [`LocateService::items`]) and how well.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub ordinal: usize,
    pub score: f32,
}

/// The position estimate drawn from the top matches.
#[derive(Clone, Debug, Serialize)]
pub struct Estimate {
    pub lat: f64,
    pub lon: f64,
    /// Uncertainty radius in metres.
    pub radius_m: f64,
    /// In (0, 1].
    pub confidence: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heading_deg: Option<f64>,
    /// Matches that agree on the estimate.
    pub support: usize,
}

/// What a locate job returns.
#[derive(Clone, Debug, Default)]
pub struct Outcome {
    /// Best first.
    pub hits: Vec<Hit>,
    pub estimate: Option<Estimate>,
    /// Milliseconds per stage (e.g. features, pool, search), reported to the client and to /metrics.
    pub timings_ms: BTreeMap<String, f64>,
}

/// What the service needs from a place-recognition engine. Implementations must be thread-safe:
/// `locate` is called from several blocking threads at once.
pub trait LocateService: Send + Sync + 'static {
    /// The database, by ordinal. Called once, when the router is built.
    fn items(&self) -> Vec<DbItem>;
    /// The `top` best matches of a decoded photo and the position estimate. Blocking CPU work.
    fn locate(&self, image: &image::RgbImage, top: usize) -> anyhow::Result<Outcome>;
    /// A description for /healthz (model, index); no secrets, no file contents.
    fn info(&self) -> serde_json::Value {
        serde_json::Value::Null
    }
}

/// Service limits. The defaults suit one CPU-bound locator on a small machine.
#[derive(Clone, Debug)]
pub struct Config {
    /// Largest accepted upload (bytes); larger requests get 413.
    pub max_upload_bytes: usize,
    /// Decode limits for uploads and database images (refused before decoding: bomb protection).
    pub image_limits: ImageLimits,
    /// Locate jobs running at once (match the locator's network sessions).
    pub workers: usize,
    /// Locate requests that may wait for a worker; beyond that, 503 at once.
    pub queue: usize,
    /// Whole-request deadline: upload, wait and work.
    pub request_timeout: Duration,
    /// Matches returned when the request does not say.
    pub default_top: usize,
    /// Most matches a request may ask for.
    pub max_top: usize,
    /// Default thumbnail box (pixels); requests may ask for 32..=512.
    pub thumb_side: u32,
    /// Byte bound of the thumbnail cache.
    pub thumb_cache_bytes: usize,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            // A 50 MP phone JPEG is ~20 MB; anything bigger is not a photo someone snapped.
            max_upload_bytes: 25 << 20,
            // 50 MP decodes to 150 MB of RGB; with a few workers that stays within a small
            // machine's memory, unlike the 100 MP of the batch tools.
            image_limits: ImageLimits { max_side: 16384, max_pixels: 50_000_000 },
            workers: 1,
            queue: 32,
            request_timeout: Duration::from_secs(30),
            default_top: 10,
            max_top: 100,
            thumb_side: 256,
            thumb_cache_bytes: 32 << 20,
        }
    }
}

struct App {
    svc: Arc<dyn LocateService>,
    items: Vec<DbItem>,
    by_id: HashMap<String, usize>,
    cfg: Config,
    metrics: Metrics,
    work: Arc<Semaphore>,
    thumb_work: Arc<Semaphore>,
    thumbs: ThumbCache,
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
        metrics: Metrics::default(),
    });
    Router::new()
        .route("/", get(page))
        .route("/index.html", get(page))
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics_text))
        .route("/v1/locate", post(locate))
        .route("/v1/items", get(items_list))
        .route("/v1/images/{id}", get(image_file))
        .route("/v1/images/{id}/thumbnail", get(thumbnail))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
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
    ApiError::new(Kind::Internal, format!("internal error: {what}")).into_response()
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
    let kind = resp.extensions().get::<Kind>().map(|k| k.code());
    app.metrics.record_request(&route, &method, resp.status().as_u16(), t.elapsed().as_secs_f64(), kind);
    // Answers are data, never to be sniffed into something executable.
    resp.headers_mut().insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    resp
}

async fn page() -> Response {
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

async fn not_found() -> ApiError {
    ApiError::new(Kind::NotFound, "no such route; see GET / for the page and /v1/locate, /v1/items, /v1/images/{id}, /healthz, /metrics")
}

async fn method_not_allowed() -> Response {
    let mut r = ApiError::new(Kind::BadRequest, "method not allowed on this route").into_response();
    *r.status_mut() = StatusCode::METHOD_NOT_ALLOWED;
    r
}

async fn healthz(State(app): State<Arc<App>>) -> Json<serde_json::Value> {
    Json(serde_json::json!({
        "status": "ok",
        "items": app.items.len(),
        "workers": app.cfg.workers,
        "queue": app.cfg.queue,
        "running": app.metrics.running.load(Ordering::Relaxed),
        "admitted": app.metrics.admitted.load(Ordering::Relaxed),
        "requests": app.metrics.total_requests(),
        "engine": app.svc.info(),
    }))
}

async fn metrics_text(State(app): State<Arc<App>>) -> Response {
    let body = app.metrics.render(app.items.len(), app.cfg.workers, app.cfg.queue);
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4; charset=utf-8")], body).into_response()
}

/// Percent-encodes an id for a URL path segment: everything but unreserved characters, so ids
/// with '/', '%', '?' or spaces still name exactly one segment.
pub fn encode_id(id: &str) -> String {
    let mut s = String::with_capacity(id.len());
    for b in id.bytes() {
        if b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'~') {
            s.push(b as char);
        } else {
            s.push_str(&format!("%{b:02X}"));
        }
    }
    s
}

#[derive(Serialize)]
struct ItemOut<'a> {
    ordinal: usize,
    id: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    lat: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    lon: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    heading_deg: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    frame: Option<i64>,
    image_url: String,
    thumbnail_url: String,
}

fn item_out(i: usize, it: &DbItem) -> ItemOut<'_> {
    let e = encode_id(&it.id);
    ItemOut {
        ordinal: i,
        id: &it.id,
        lat: it.lat,
        lon: it.lon,
        heading_deg: it.heading_deg,
        frame: it.frame,
        image_url: format!("/v1/images/{e}"),
        thumbnail_url: format!("/v1/images/{e}/thumbnail"),
    }
}

fn geo(it: &DbItem) -> Option<(f64, f64)> {
    Some((it.lat?, it.lon?))
}

async fn items_list(State(app): State<Arc<App>>) -> Response {
    let list: Vec<ItemOut> = app.items.iter().enumerate().map(|(i, it)| item_out(i, it)).collect();
    let body = serde_json::json!({
        "count": list.len(),
        "with_position": app.items.iter().filter(|it| geo(it).is_some()).count(),
        "with_frame": app.items.iter().filter(|it| it.frame.is_some()).count(),
        "max_upload_bytes": app.cfg.max_upload_bytes,
        "default_top": app.cfg.default_top,
        "max_top": app.cfg.max_top,
        "items": list,
    });
    ([(header::CACHE_CONTROL, "no-cache")], Json(body)).into_response()
}

/// Resolves a URL id to an ordinal. Only ids from the index exist; anything else, including
/// every path-like string ("../x", "/etc/passwd"), is simply unknown.
fn lookup(app: &App, id: Result<UrlPath<String>, axum::extract::rejection::PathRejection>) -> Result<usize, ApiError> {
    let UrlPath(id) = id.map_err(|e| ApiError::new(Kind::BadRequest, format!("bad image id in the URL: {e}")))?;
    app.by_id.get(&id).copied().ok_or_else(|| {
        let shown: String = id.chars().take(80).collect();
        ApiError::new(Kind::NotFound, format!("unknown image id {shown:?}: ids are the database ids listed by /v1/items, not file paths"))
    })
}

fn image_content_type(bytes: &[u8]) -> &'static str {
    match image::guess_format(bytes) {
        Ok(image::ImageFormat::Jpeg) => "image/jpeg",
        Ok(image::ImageFormat::Png) => "image/png",
        Ok(image::ImageFormat::WebP) => "image/webp",
        Ok(image::ImageFormat::Gif) => "image/gif",
        Ok(image::ImageFormat::Bmp) => "image/bmp",
        Ok(image::ImageFormat::Tiff) => "image/tiff",
        _ => "application/octet-stream",
    }
}

async fn image_file(
    State(app): State<Arc<App>>,
    id: Result<UrlPath<String>, axum::extract::rejection::PathRejection>,
) -> Result<Response, ApiError> {
    let i = lookup(&app, id)?;
    let path = &app.items[i].path;
    let bytes = tokio::fs::read(path).await.map_err(|e| {
        // The server's own file is missing: not the client's fault, and its path stays private.
        eprintln!("vpr serve: cannot read database image {}: {e}", path.display());
        ApiError::new(Kind::Internal, format!("the image file of {:?} cannot be read", app.items[i].id))
    })?;
    Ok((
        [(header::CONTENT_TYPE, image_content_type(&bytes)), (header::CACHE_CONTROL, "public, max-age=3600")],
        bytes,
    )
        .into_response())
}

fn query_params(q: &Option<String>) -> Vec<(String, String)> {
    q.as_deref()
        .unwrap_or("")
        .split('&')
        .filter(|s| !s.is_empty())
        .map(|kv| match kv.split_once('=') {
            Some((k, v)) => (k.to_string(), v.to_string()),
            None => (kv.to_string(), String::new()),
        })
        .collect()
}

async fn thumbnail(
    State(app): State<Arc<App>>,
    id: Result<UrlPath<String>, axum::extract::rejection::PathRejection>,
    RawQuery(q): RawQuery,
) -> Result<Response, ApiError> {
    let i = lookup(&app, id)?;
    let mut side = app.cfg.thumb_side;
    for (k, v) in query_params(&q) {
        if k == "size" {
            side = match v.parse::<u32>() {
                Ok(s) if (32..=512).contains(&s) => s,
                _ => return Err(ApiError::new(Kind::BadRequest, format!("size must be a whole number of pixels in 32..=512, not {v:?}"))),
            };
        }
    }
    let jpeg = match app.thumbs.get(i, side) {
        Some(j) => {
            app.metrics.record_thumb(true);
            j
        }
        None => {
            app.metrics.record_thumb(false);
            let permit = app.thumb_work.clone().acquire_owned().await.map_err(|_| ApiError::new(Kind::Internal, "shutting down"))?;
            let path = app.items[i].path.clone();
            let limits = app.cfg.image_limits;
            let job = tokio::task::spawn_blocking(move || {
                let _permit = permit;
                thumbs::render(&path, side, limits).map_err(|e| (path, e))
            });
            let jpeg = match tokio::time::timeout(app.cfg.request_timeout, job).await {
                Err(_) => return Err(ApiError::new(Kind::Timeout, "thumbnail took too long")),
                Ok(Err(e)) => return Err(ApiError::new(Kind::Internal, format!("thumbnail job failed: {e}"))),
                Ok(Ok(Err((path, e)))) => {
                    eprintln!("vpr serve: thumbnail of {}: {e}", path.display());
                    return Err(ApiError::new(Kind::Internal, format!("the image of {:?} cannot be read: {e}", app.items[i].id)));
                }
                Ok(Ok(Ok(j))) => Arc::new(j),
            };
            app.thumbs.put(i, side, jpeg.clone());
            jpeg
        }
    };
    Ok(([(header::CONTENT_TYPE, "image/jpeg"), (header::CACHE_CONTROL, "public, max-age=3600")], jpeg.to_vec()).into_response())
}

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
        _ => Err(ApiError::new(Kind::BadRequest, format!("top must be a whole number in 1..={max}, not {v:?}"))),
    }
}

enum Upload {
    Raw,
    Multipart(String),
}

/// Which body form the Content-Type announces. A missing type is taken as raw bytes (what
/// `curl --data-binary` without -H sends is form-urlencoded, which is refused with a hint).
fn classify(headers: &HeaderMap) -> Result<Upload, ApiError> {
    let Some(ct) = headers.get(header::CONTENT_TYPE) else { return Ok(Upload::Raw) };
    let ct = ct.to_str().map_err(|_| ApiError::new(Kind::UnsupportedMediaType, "the Content-Type header is not readable text"))?;
    let essence = ct.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    match essence.as_str() {
        "image/jpeg" | "image/jpg" | "image/pjpeg" | "image/png" | "image/webp" | "application/octet-stream" => Ok(Upload::Raw),
        "multipart/form-data" => multer::parse_boundary(ct)
            .map(Upload::Multipart)
            .map_err(|e| ApiError::new(Kind::BadRequest, format!("multipart/form-data without a usable boundary: {e}"))),
        _ => Err(ApiError::new(
            Kind::UnsupportedMediaType,
            format!(
                "Content-Type {essence:?} is not supported: send the photo as image/jpeg, image/png, image/webp or \
                 application/octet-stream, or as multipart/form-data with an \"image\" field"
            ),
        )),
    }
}

/// Reads the body up to `limit` bytes before `deadline`. An oversize body is drained (up to a
/// bound) before answering 413, so the client reads the answer instead of a reset connection.
async fn read_body(body: Body, limit: usize, deadline: tokio::time::Instant) -> Result<Bytes, ApiError> {
    let mut body = body;
    let mut buf: Vec<u8> = Vec::new();
    let mut total = 0usize;
    let drain_cap = drain_cap(limit);
    loop {
        let frame = match tokio::time::timeout_at(deadline, body.frame()).await {
            Err(_) => return Err(ApiError::new(Kind::UploadTimeout, "the upload did not arrive before the request timeout")),
            Ok(None) => break,
            Ok(Some(Err(e))) => {
                let msg = e.to_string();
                return Err(ApiError::new(Kind::BadRequest, format!("the upload broke off: {msg}")));
            }
            Ok(Some(Ok(f))) => f,
        };
        let Ok(data) = frame.into_data() else { continue };
        total = total.saturating_add(data.len());
        if total <= limit {
            buf.extend_from_slice(&data);
        } else {
            buf = Vec::new();
            if total > drain_cap {
                break;
            }
        }
    }
    if total > limit {
        return Err(too_large(limit, Some(total)));
    }
    Ok(Bytes::from(buf))
}

/// How much of an oversize body is read and dropped before answering 413: closing a socket with
/// unread data resets it, and the client would see a broken connection instead of the answer.
fn drain_cap(limit: usize) -> usize {
    limit.saturating_mul(4).max(limit.saturating_add(16 << 20))
}

fn too_large(limit: usize, got: Option<usize>) -> ApiError {
    let got = got.map_or(String::new(), |g| format!(" (got at least {g} bytes)"));
    ApiError::new(Kind::TooLarge, format!("the upload is larger than the limit of {limit} bytes{got}"))
}

/// The image (and an optional `top`) from a multipart body: the field named image, photo or
/// file, else the first field with a file name.
async fn from_multipart(bytes: Bytes, boundary: String, limit: usize) -> Result<(Bytes, Option<String>), ApiError> {
    let stream = futures_util::stream::once(async move { Ok::<Bytes, std::io::Error>(bytes) });
    let constraints = multer::Constraints::new().size_limit(multer::SizeLimit::new().whole_stream(limit as u64 + (1 << 20)));
    let mut mp = multer::Multipart::with_constraints(stream, boundary, constraints);
    let mut image = None;
    let mut top = None;
    loop {
        let field = match mp.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => return Err(ApiError::new(Kind::BadRequest, format!("malformed multipart body: {e}"))),
        };
        let name = field.name().unwrap_or("").to_string();
        let is_file = field.file_name().is_some();
        let data = field.bytes().await.map_err(|e| ApiError::new(Kind::BadRequest, format!("malformed multipart field {name:?}: {e}")))?;
        if name == "top" {
            top = Some(String::from_utf8_lossy(&data).into_owned());
        } else if image.is_none() && (matches!(name.as_str(), "image" | "photo" | "file") || is_file) {
            image = Some(data);
        }
    }
    let image = image.ok_or_else(|| ApiError::new(Kind::BadRequest, "the multipart body has no \"image\" field (nor any file field)"))?;
    Ok((image, top))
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
}

#[derive(Serialize)]
struct LocateOut<'a> {
    query: QueryOut,
    top: usize,
    estimate: Option<Estimate>,
    matches: Vec<MatchOut<'a>>,
    timings_ms: BTreeMap<String, f64>,
}

async fn locate(State(app): State<Arc<App>>, headers: HeaderMap, RawQuery(q): RawQuery, body: Body) -> Result<Response, ApiError> {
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
        return Err(ApiError::new(Kind::BadImage, "empty upload: the request carries no image bytes"));
    }

    // Admission: refuse at once when workers and queue are full, rather than letting waiting
    // requests (each holding an upload in memory) grow without bound.
    let cap = (app.cfg.workers + app.cfg.queue) as i64;
    if app.metrics.admitted.fetch_add(1, Ordering::AcqRel) >= cap {
        app.metrics.admitted.fetch_sub(1, Ordering::AcqRel);
        return Err(ApiError::new(
            Kind::Overloaded,
            format!("the server is busy ({} running, {} waiting); try again shortly", app.cfg.workers, app.cfg.queue),
        ));
    }
    let admitted = Arc::new(Admitted(app.clone()));
    let wait = Instant::now();
    let permit = match tokio::time::timeout_at(deadline, app.work.clone().acquire_owned()).await {
        Err(_) => return Err(ApiError::new(Kind::Timeout, format!("no worker became free within the request timeout of {:?}", app.cfg.request_timeout))),
        Ok(Err(_)) => return Err(ApiError::new(Kind::Internal, "shutting down")),
        Ok(Ok(p)) => p,
    };
    let queue_s = wait.elapsed().as_secs_f64();
    app.metrics.record_queue_wait(queue_s);

    let job_app = app.clone();
    let job_admitted = admitted.clone();
    let n_bytes = bytes.len();
    let job = tokio::task::spawn_blocking(move || {
        let _permit = permit;
        let _admitted = job_admitted;
        job_app.metrics.running.fetch_add(1, Ordering::AcqRel);
        struct Running<'a>(&'a Metrics);
        impl Drop for Running<'_> {
            fn drop(&mut self) {
                self.0.running.fetch_sub(1, Ordering::AcqRel);
            }
        }
        let _running = Running(&job_app.metrics);
        let t = Instant::now();
        let img = vpr_data::image_io::decode_rgb(&bytes, job_app.cfg.image_limits)
            .map_err(|p| ApiError::new(Kind::BadImage, format!("cannot use the uploaded image: {p}")))?;
        let decode_ms = t.elapsed().as_secs_f64() * 1e3;
        let dims = img.dimensions();
        let out = job_app.svc.locate(&img, top).map_err(|e| ApiError::new(Kind::Internal, format!("locate failed: {e:#}")))?;
        Ok::<_, ApiError>((out, dims, decode_ms))
    });
    let (out, (w, h), decode_ms) = match tokio::time::timeout_at(deadline, job).await {
        Err(_) => {
            return Err(ApiError::new(Kind::Timeout, format!("the query did not finish within the request timeout of {:?}", app.cfg.request_timeout)))
        }
        Ok(Err(e)) => {
            let what = if e.is_panic() { "the locate job panicked" } else { "the locate job was cancelled" };
            eprintln!("vpr serve: {what}: {e}");
            return Err(ApiError::new(Kind::Internal, what));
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
        .hits
        .iter()
        .filter(|h| h.ordinal < app.items.len())
        .enumerate()
        .map(|(r, h)| {
            let it = &app.items[h.ordinal];
            let distance_m = match (&est, geo(it)) {
                (Some(e), Some((lat, lon))) => Some(vpr_geo::haversine(e.lat, e.lon, lat, lon)),
                _ => None,
            };
            MatchOut { rank: r + 1, item: item_out(h.ordinal, it), score: h.score, distance_m }
        })
        .collect();
    let body = LocateOut { query: QueryOut { width: w, height: h, bytes: n_bytes }, top, estimate: est, matches, timings_ms: timings };
    Ok(Json(body).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_become_one_path_segment() {
        assert_eq!(encode_id("db1.jpg"), "db1.jpg");
        assert_eq!(encode_id("sub/dir x/@1@2@.jpg"), "sub%2Fdir%20x%2F%401%402%40.jpg");
        assert_eq!(encode_id("../etc"), "..%2Fetc");
        assert_eq!(encode_id("é"), "%C3%A9");
    }

    #[test]
    fn content_types_choose_the_body_form() {
        let h = |ct: &str| {
            let mut m = HeaderMap::new();
            m.insert(header::CONTENT_TYPE, HeaderValue::from_str(ct).unwrap());
            m
        };
        assert!(matches!(classify(&HeaderMap::new()), Ok(Upload::Raw)));
        assert!(matches!(classify(&h("image/JPEG")), Ok(Upload::Raw)));
        assert!(matches!(classify(&h("multipart/form-data; boundary=abc")), Ok(Upload::Multipart(b)) if b == "abc"));
        assert_eq!(classify(&h("multipart/form-data")).err().unwrap().kind, Kind::BadRequest);
        assert_eq!(classify(&h("text/plain")).err().unwrap().kind, Kind::UnsupportedMediaType);
    }
}
