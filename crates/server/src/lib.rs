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
//! - `GET /v1/items` — the whole database (ids, positions, image URLs);
//! - `GET /v1/map` and `GET /v1/map/points?bbox=x0,y0,x1,y1&cell=C` — the map: its plane, and
//!   the positions inside a box binned into cells (level of detail, so a city's 259,040 images
//!   arrive as a few thousand cells at the city-wide zoom);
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
pub mod map;
pub mod metrics;
mod pages;
pub mod thumbs;
mod upload;

pub use api::{check_api_key, check_tile_url, Config, LocateService, Outcome};
pub use app::{router, router_with_reload, serve, Reloader};
pub use images::encode_id;
pub use upload::parse_upload;
/// The HTTP types of [`parse_upload`]'s signature.
pub use axum::http;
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
    fn tile_urls_are_http_templates_with_a_plain_host() {
        use crate::api::{check_tile_url, url_origin};
        assert!(check_tile_url("https://tile.example.org/{z}/{x}/{y}.png").is_ok());
        assert_eq!(url_origin("http://127.0.0.1:8081/{z}/{x}/{y}.png").as_deref(), Some("http://127.0.0.1:8081"));
        assert!(check_tile_url("https://tile.example.org/{z}/{x}.png").unwrap_err().contains("no {y}"));
        assert!(check_tile_url("javascript:alert(1)//{z}{x}{y}").unwrap_err().contains("not an http"));
        assert!(check_tile_url("ftp://tiles/{z}/{x}/{y}").is_err());
        // Nothing that could end the policy's directive or add a source sneaks into the CSP.
        assert!(check_tile_url("https://a.org;script-src *'/{z}/{x}/{y}").is_err());
        assert!(check_tile_url("https:///{z}/{x}/{y}").is_err());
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
