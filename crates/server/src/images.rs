//! The database for the page: the item list, the images by id and their thumbnails.

use axum::extract::{Path as UrlPath, RawQuery, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use std::sync::Arc;
use vpr_core::Place;

use crate::app::{App, Snapshot};
use crate::error::{ApiError, ErrorCode};
use crate::thumbs;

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
pub(crate) struct ItemOut<'a> {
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

pub(crate) fn item_out(i: usize, it: &Place) -> ItemOut<'_> {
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

pub(crate) fn geo(it: &Place) -> Option<(f64, f64)> {
    it.lat_lon()
}

/// `GET /v1/items[?offset=N&limit=M]`: the database, whole or a page of it (a city's 259,040
/// images are ~60 MB of JSON at once; pages of a few thousand are not). `next_offset` says where
/// the next page starts (null after the last).
pub(crate) async fn items_list(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> Result<Response, ApiError> {
    let snap = app.snap();
    let n = snap.items.len();
    let (mut offset, mut limit) = (0usize, n);
    for (k, v) in query_params(&q) {
        let num = || v.parse::<usize>().map_err(|_| ApiError::new(ErrorCode::BadRequest, format!("{k} must be a whole number, not {v:?}")));
        match k.as_str() {
            "offset" => offset = num()?,
            "limit" => limit = num()?,
            _ => return Err(ApiError::new(ErrorCode::BadRequest, format!("unknown parameter {k:?}: /v1/items takes offset and limit"))),
        }
    }
    let end = offset.saturating_add(limit).min(n);
    let start = offset.min(end);
    let list: Vec<ItemOut> = (start..end).map(|i| item_out(i, &snap.items[i])).collect();
    let body = serde_json::json!({
        "count": n,
        "with_position": snap.with_position,
        "with_frame": snap.with_frame,
        "max_upload_bytes": app.cfg.max_upload_bytes,
        "default_top": app.cfg.default_top,
        "max_top": app.cfg.max_top,
        "offset": start,
        "next_offset": (end < n).then_some(end),
        "items": list,
    });
    Ok(([(header::CACHE_CONTROL, "no-cache")], Json(body)).into_response())
}

/// Resolves a URL id to an ordinal. Only ids from the index exist; anything else, including
/// every path-like string ("../x", "/etc/passwd"), is simply unknown.
fn lookup(snap: &Snapshot, id: Result<UrlPath<String>, axum::extract::rejection::PathRejection>) -> Result<usize, ApiError> {
    let UrlPath(id) = id.map_err(|e| ApiError::new(ErrorCode::BadRequest, format!("bad image id in the URL: {e}")))?;
    snap.by_id.get(&id).copied().ok_or_else(|| {
        let shown: String = id.chars().take(80).collect();
        ApiError::new(ErrorCode::NotFound, format!("unknown image id {shown:?}: ids are the database ids listed by /v1/items, not file paths"))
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

pub(crate) async fn image_file(
    State(app): State<Arc<App>>,
    id: Result<UrlPath<String>, axum::extract::rejection::PathRejection>,
) -> Result<Response, ApiError> {
    let snap = app.snap();
    let i = lookup(&snap, id)?;
    let path = std::path::Path::new(&snap.items[i].path);
    let bytes = tokio::fs::read(path).await.map_err(|e| {
        // The server's own file is missing: not the client's fault, and its path stays private.
        tracing::warn!("cannot read database image {}: {e}", path.display());
        ApiError::new(ErrorCode::Internal, format!("the image file of {:?} cannot be read", snap.items[i].id))
    })?;
    Ok((
        [(header::CONTENT_TYPE, image_content_type(&bytes)), (header::CACHE_CONTROL, "public, max-age=3600")],
        bytes,
    )
        .into_response())
}

pub(crate) fn query_params(q: &Option<String>) -> Vec<(String, String)> {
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

pub(crate) async fn thumbnail(
    State(app): State<Arc<App>>,
    id: Result<UrlPath<String>, axum::extract::rejection::PathRejection>,
    RawQuery(q): RawQuery,
) -> Result<Response, ApiError> {
    let snap = app.snap();
    let i = lookup(&snap, id)?;
    let mut side = app.cfg.thumb_side;
    for (k, v) in query_params(&q) {
        if k == "size" {
            side = match v.parse::<u32>() {
                Ok(s) if (32..=512).contains(&s) => s,
                _ => return Err(ApiError::new(ErrorCode::BadRequest, format!("size must be a whole number of pixels in 32..=512, not {v:?}"))),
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
            let permit = app.thumb_work.clone().acquire_owned().await.map_err(|_| ApiError::new(ErrorCode::Internal, "shutting down"))?;
            let path = std::path::PathBuf::from(&snap.items[i].path);
            let limits = app.cfg.image_limits;
            let job = tokio::task::spawn_blocking(move || {
                let _permit = permit;
                thumbs::render(&path, side, limits).map_err(|e| (path, e))
            });
            let jpeg = match tokio::time::timeout(app.cfg.request_timeout, job).await {
                Err(_) => return Err(ApiError::new(ErrorCode::Timeout, "thumbnail took too long")),
                Ok(Err(e)) => return Err(ApiError::new(ErrorCode::Internal, format!("thumbnail job failed: {e}"))),
                Ok(Ok(Err((path, e)))) => {
                    tracing::warn!("thumbnail of {}: {e}", path.display());
                    return Err(ApiError::new(ErrorCode::Internal, format!("the image of {:?} cannot be read: {e}", snap.items[i].id)));
                }
                Ok(Ok(Ok(j))) => Arc::new(j),
            };
            app.thumbs.put(i, side, jpeg.clone());
            jpeg
        }
    };
    Ok(([(header::CONTENT_TYPE, "image/jpeg"), (header::CACHE_CONTROL, "public, max-age=3600")], jpeg.to_vec()).into_response())
}

