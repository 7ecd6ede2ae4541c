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

pub mod api;
mod app;
pub mod client;
pub mod error;
mod images;
pub mod load;
mod locate;
pub mod metrics;
mod pages;
pub mod thumbs;
mod upload;

pub use api::{Config, LocateService, Outcome};
pub use app::{router, serve};
pub use images::encode_id;
pub use vpr_core::{Estimate, Match, Place};

#[cfg(test)]
mod tests {
    use crate::images::encode_id;
    use crate::upload::{classify, Upload};
    use crate::error::ErrorCode;
    use axum::http::{header, HeaderMap, HeaderValue};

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
        assert_eq!(classify(&h("multipart/form-data")).err().unwrap().kind, ErrorCode::BadRequest);
        assert_eq!(classify(&h("text/plain")).err().unwrap().kind, ErrorCode::UnsupportedMediaType);
    }
}
