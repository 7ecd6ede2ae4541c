//! What the service needs from a place-recognition engine ([`LocateService`]) and its limits
//! ([`Config`]).

use std::collections::BTreeMap;
use std::time::Duration;
use vpr_core::{Estimate, Match, Place};
use vpr_data::ImageLimits;

/// What a locate job returns.
#[derive(Clone, Debug, Default)]
pub struct Outcome {
    /// Best first.
    pub matches: Vec<Match>,
    pub estimate: Option<Estimate>,
    /// Milliseconds per stage (e.g. features, pool, search), reported to the client and to /metrics.
    pub timings_ms: BTreeMap<String, f64>,
}

/// What the service needs from a place-recognition engine. Implementations must be thread-safe:
/// `locate` is called from several blocking threads at once.
pub trait LocateService: Send + Sync + 'static {
    /// The database, by ordinal (the ordinals of [`Match`]). Called once, when the router is
    /// built. A place's `path` is the image file the service reads for `/v1/images/{id}`: it comes
    /// from the index, never from a request.
    fn items(&self) -> Vec<Place>;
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
    /// A map tile server for street context under the page's map, as a URL template with
    /// `{z}`, `{x}`, `{y}` (e.g. `https://tile.example.org/{z}/{x}/{y}.png`). Off by default:
    /// the page then draws the database alone and asks no other server for anything.
    pub tile_url: Option<String>,
    /// When set, every route but the page itself and `/healthz` needs this key: as
    /// `Authorization: Bearer KEY`, `X-Api-Key: KEY`, or the page's cookie `vpr_api_key=KEY`
    /// (which the page sets when the user types the key in; images load with it).
    pub api_key: Option<String>,
}

/// Checks a tile URL template: http(s), a host, and `{z}`, `{x}`, `{y}` in it.
pub fn check_tile_url(t: &str) -> Result<(), String> {
    if url_origin(t).is_none() {
        return Err(format!("{t:?} is not an http:// or https:// URL with a host"));
    }
    for k in ["{z}", "{x}", "{y}"] {
        if !t.contains(k) {
            return Err(format!("{t:?} has no {k}: a tile URL template names {{z}}, {{x}} and {{y}}, e.g. https://tile.example.org/{{z}}/{{x}}/{{y}}.png"));
        }
    }
    Ok(())
}

/// `scheme://host[:port]` of an http(s) URL whose host part is plain (letters, digits, `.-:[]`).
pub fn url_origin(t: &str) -> Option<String> {
    let (scheme, rest) = t.split_once("://")?;
    if scheme != "http" && scheme != "https" {
        return None;
    }
    let host = rest.split('/').next()?;
    let plain = !host.is_empty() && host.bytes().all(|b| b.is_ascii_alphanumeric() || b".-:[]".contains(&b));
    plain.then(|| format!("{scheme}://{host}"))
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
            tile_url: None,
            api_key: None,
        }
    }
}


/// Checks an API key: long enough to resist guessing, and plain characters (it travels in a
/// header and a cookie).
pub fn check_api_key(k: &str) -> Result<(), String> {
    if k.len() < 16 {
        return Err(format!("an API key needs at least 16 characters, this one has {}", k.len()));
    }
    if !k.bytes().all(|b| b.is_ascii_graphic() && b != b';' && b != b',' && b != b'"' && b != b'\\') {
        return Err("an API key may hold printable ASCII only, without ; , \" or \\ (it travels in a header and a cookie)".into());
    }
    Ok(())
}
