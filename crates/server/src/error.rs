//! Every failure a client can cause or meet is answered as JSON `{"error": {"code", "message"}}` with
//! the matching HTTP status, so a script can branch on `code` and a person can read `message`.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// The kinds of failure, each with a fixed status and a stable machine-readable code.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorCode {
    /// The upload exceeds the configured maximum size (413).
    TooLarge,
    /// The bytes are not an image we can decode, or the image exceeds the decode limits (400).
    BadImage,
    /// The request itself is malformed: a bad `top`, a multipart body without an image (400).
    BadRequest,
    /// The Content-Type is not an image, octet-stream or multipart (415).
    UnsupportedMediaType,
    /// No database image has this id (404).
    NotFound,
    /// Every worker is busy and the wait queue is full (503, with Retry-After).
    Overloaded,
    /// The request took longer than the configured timeout (503 while working, 408 while uploading).
    Timeout,
    /// The upload stopped arriving before the timeout (408).
    UploadTimeout,
    /// The service requires an API key and the request carries none, or a wrong one (401).
    Unauthorized,
    /// A failure inside the server: not the client's fault (500).
    Internal,
}

impl ErrorCode {
    pub fn status(self) -> StatusCode {
        match self {
            ErrorCode::TooLarge => StatusCode::PAYLOAD_TOO_LARGE,
            ErrorCode::BadImage | ErrorCode::BadRequest => StatusCode::BAD_REQUEST,
            ErrorCode::UnsupportedMediaType => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ErrorCode::NotFound => StatusCode::NOT_FOUND,
            ErrorCode::Overloaded | ErrorCode::Timeout => StatusCode::SERVICE_UNAVAILABLE,
            ErrorCode::UploadTimeout => StatusCode::REQUEST_TIMEOUT,
            ErrorCode::Unauthorized => StatusCode::UNAUTHORIZED,
            ErrorCode::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The code in the JSON body and the `kind` label of the error metric.
    pub fn code(self) -> &'static str {
        match self {
            ErrorCode::TooLarge => "too_large",
            ErrorCode::BadImage => "bad_image",
            ErrorCode::BadRequest => "bad_request",
            ErrorCode::UnsupportedMediaType => "unsupported_media_type",
            ErrorCode::NotFound => "not_found",
            ErrorCode::Overloaded => "overloaded",
            ErrorCode::Timeout => "timeout",
            ErrorCode::UploadTimeout => "upload_timeout",
            ErrorCode::Unauthorized => "unauthorized",
            ErrorCode::Internal => "internal",
        }
    }
}

/// An error answer: a kind and a message naming the problem.
#[derive(Debug)]
pub struct ApiError {
    pub kind: ErrorCode,
    pub message: String,
}

impl ApiError {
    pub fn new(kind: ErrorCode, message: impl Into<String>) -> Self {
        ApiError { kind, message: message.into() }
    }
}

#[derive(Serialize)]
struct Body<'a> {
    error: Inner<'a>,
}

#[derive(Serialize)]
struct Inner<'a> {
    code: &'a str,
    status: u16,
    message: &'a str,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.kind.status();
        let body = serde_json::to_vec(&Body {
            error: Inner { code: self.kind.code(), status: status.as_u16(), message: &self.message },
        })
        .unwrap_or_else(|_| b"{\"error\":{\"code\":\"internal\"}}".to_vec());
        let mut resp = (status, [(header::CONTENT_TYPE, "application/json")], body).into_response();
        if self.kind == ErrorCode::Unauthorized {
            resp.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer realm=\"vpr\""));
        }
        if self.kind == ErrorCode::Overloaded {
            // Tell well-behaved clients when to come back instead of hammering a full queue.
            resp.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
        }
        // The metrics layer reads the kind from here to label the error counter.
        resp.extensions_mut().insert(self.kind);
        resp
    }
}
