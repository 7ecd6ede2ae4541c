//! Reading an uploaded photo: raw bytes or a multipart form, within the size limit and the
//! request deadline.

use axum::body::{Body, Bytes};
use axum::http::{header, HeaderMap};
use http_body_util::BodyExt;

use crate::error::{ApiError, ErrorCode};

pub(crate) enum Upload {
    Raw,
    Multipart(String),
}

/// Which body form the Content-Type announces. A missing type is taken as raw bytes (what
/// `curl --data-binary` without -H sends is form-urlencoded, which is refused with a hint).
pub(crate) fn classify(headers: &HeaderMap) -> Result<Upload, ApiError> {
    let Some(ct) = headers.get(header::CONTENT_TYPE) else { return Ok(Upload::Raw) };
    let ct = ct.to_str().map_err(|_| ApiError::new(ErrorCode::UnsupportedMediaType, "the Content-Type header is not readable text"))?;
    let essence = ct.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    match essence.as_str() {
        "image/jpeg" | "image/jpg" | "image/pjpeg" | "image/png" | "image/webp" | "application/octet-stream" => Ok(Upload::Raw),
        "multipart/form-data" => multer::parse_boundary(ct)
            .map(Upload::Multipart)
            .map_err(|e| ApiError::new(ErrorCode::BadRequest, format!("multipart/form-data without a usable boundary: {e}"))),
        _ => Err(ApiError::new(
            ErrorCode::UnsupportedMediaType,
            format!(
                "Content-Type {essence:?} is not supported: send the photo as image/jpeg, image/png, image/webp or \
                 application/octet-stream, or as multipart/form-data with an \"image\" field"
            ),
        )),
    }
}

/// Reads the body up to `limit` bytes before `deadline`. An oversize body is drained (up to a
/// bound) before answering 413, so the client reads the answer instead of a reset connection.
pub(crate) async fn read_body(body: Body, limit: usize, deadline: tokio::time::Instant) -> Result<Bytes, ApiError> {
    let mut body = body;
    let mut buf: Vec<u8> = Vec::new();
    let mut total = 0usize;
    let drain_cap = drain_cap(limit);
    loop {
        let frame = match tokio::time::timeout_at(deadline, body.frame()).await {
            Err(_) => return Err(ApiError::new(ErrorCode::UploadTimeout, "the upload did not arrive before the request timeout")),
            Ok(None) => break,
            Ok(Some(Err(e))) => {
                let msg = e.to_string();
                return Err(ApiError::new(ErrorCode::BadRequest, format!("the upload broke off: {msg}")));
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
pub(crate) fn drain_cap(limit: usize) -> usize {
    limit.saturating_mul(4).max(limit.saturating_add(16 << 20))
}

pub(crate) fn too_large(limit: usize, got: Option<usize>) -> ApiError {
    let got = got.map_or(String::new(), |g| format!(" (got at least {g} bytes)"));
    ApiError::new(ErrorCode::TooLarge, format!("the upload is larger than the limit of {limit} bytes{got}"))
}

/// The image (and an optional `top`) from a multipart body: the field named image, photo or
/// file, else the first field with a file name.
pub(crate) async fn from_multipart(bytes: Bytes, boundary: String, limit: usize) -> Result<(Bytes, Option<String>), ApiError> {
    let stream = futures_util::stream::once(async move { Ok::<Bytes, std::io::Error>(bytes) });
    let constraints = multer::Constraints::new().size_limit(multer::SizeLimit::new().whole_stream(limit as u64 + (1 << 20)));
    let mut mp = multer::Multipart::with_constraints(stream, boundary, constraints);
    let mut image = None;
    let mut top = None;
    loop {
        let field = match mp.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => return Err(ApiError::new(ErrorCode::BadRequest, format!("malformed multipart body: {e}"))),
        };
        let name = field.name().unwrap_or("").to_string();
        let is_file = field.file_name().is_some();
        let data = field.bytes().await.map_err(|e| ApiError::new(ErrorCode::BadRequest, format!("malformed multipart field {name:?}: {e}")))?;
        if name == "top" {
            top = Some(String::from_utf8_lossy(&data).into_owned());
        } else if image.is_none() && (matches!(name.as_str(), "image" | "photo" | "file") || is_file) {
            image = Some(data);
        }
    }
    let image = image.ok_or_else(|| ApiError::new(ErrorCode::BadRequest, "the multipart body has no \"image\" field (nor any file field)"))?;
    Ok((image, top))
}


/// The photo (and a `top` field) of a whole request body as the service reads it: its
/// Content-Type says raw bytes or a multipart form, parsed as `/v1/locate` parses it. For the
/// fuzz target of the upload path (the body is all at hand, so the parse never waits).
pub fn parse_upload(headers: &HeaderMap, body: Bytes, limit: usize) -> Result<(Bytes, Option<String>), ApiError> {
    use futures_util::FutureExt;
    match classify(headers)? {
        Upload::Raw => Ok((body, None)),
        Upload::Multipart(boundary) => from_multipart(body, boundary, limit)
            .now_or_never()
            .unwrap_or_else(|| Err(ApiError::new(ErrorCode::Internal, "the multipart parser waited on a body that is all at hand"))),
    }
}
