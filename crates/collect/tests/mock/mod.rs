//! A local HTTP server that answers as Mapillary API v4 and the Street View Static API document
//! (request paths, parameters, JSON fields, status values, JPEG bodies), with scripted faults:
//! 429 storms, malformed answers, missing images and a refused key. Shared by the vpr-collect
//! client tests and the `vpr dataset fetch` CLI test (included by path).
#![allow(dead_code)]

use std::collections::{HashMap, HashSet};
use std::io::{BufRead, BufReader, Write};
use std::net::TcpListener;
use std::sync::{Arc, Mutex};

pub const KEY: &str = "test-key-0123";

#[derive(Default)]
pub struct State {
    /// Answer this many requests with 429 (Retry-After: 0) before serving.
    pub storm: usize,
    /// Answer the n-th (0-based, storms not counted) Mapillary `/images` request with a
    /// truncated JSON body.
    pub malformed_request: Option<usize>,
    images_answered: usize,
    /// Thumbnail ids answered with 404.
    pub broken_thumbs: HashSet<String>,
    /// Street View: locations (rounded "lat,lon" to 4 decimals) with no panorama.
    pub no_pano: HashSet<String>,
    /// Street View: answer the first metadata request with OVER_QUERY_LIMIT.
    pub over_limit_once: bool,
    /// Requests seen, by path (query stripped), and by full target.
    pub by_path: HashMap<String, usize>,
    pub targets: Vec<String>,
    /// Authorization headers / key parameters seen that were wrong.
    pub bad_auth: usize,
}

pub struct Mock {
    pub base: String,
    pub state: Arc<Mutex<State>>,
}

/// A small real JPEG.
pub fn jpeg(seed: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(64, 64, |x, y| image::Rgb([x as u8 * 4, y as u8 * 4, seed]));
    let mut b = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut b, 90).encode_image(&img).unwrap();
    b
}

fn query(target: &str) -> HashMap<String, String> {
    target
        .split_once('?')
        .map(|(_, q)| q.split('&').filter_map(|kv| kv.split_once('=')).map(|(k, v)| (k.to_string(), v.to_string())).collect())
        .unwrap_or_default()
}

/// The Mapillary cell (0.00015 deg of longitude) of a query box's centre.
pub fn mapillary_cell(lon: f64) -> i64 {
    (lon / 0.00015).round() as i64
}

/// Mapillary ids near a point: two per cell, the second shared with the next cell east (so
/// neighbouring points find duplicates), the first of every third cell a panorama.
fn mapillary_images(base: &str, w: f64, s: f64, e: f64, n: f64) -> String {
    let (lat, lon) = ((s + n) / 2.0, (w + e) / 2.0);
    let cell = mapillary_cell(lon);
    let items: Vec<String> = [(cell, 0.0), (cell + 1, 0.00005)]
        .iter()
        .map(|&(c, dlon)| {
            let id = 1_000_000 + c;
            format!(
                r#"{{"id":"{id}","computed_geometry":{{"type":"Point","coordinates":[{},{}]}},"compass_angle":{},"captured_at":1600000000000,"is_pano":{},"thumb_2048_url":"{base}/thumb/{id}.jpg"}}"#,
                lon + dlon,
                lat,
                (c * 37).rem_euclid(360),
                c.rem_euclid(3) == 0 && dlon == 0.0
            )
        })
        .collect();
    format!(r#"{{"data":[{}]}}"#, items.join(","))
}

pub fn start() -> Mock {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    let state = Arc::new(Mutex::new(State::default()));
    let (st, b) = (state.clone(), base.clone());
    std::thread::spawn(move || {
        for conn in listener.incoming() {
            let Ok(mut conn) = conn else { continue };
            let (st, b) = (st.clone(), b.clone());
            std::thread::spawn(move || {
                let mut reader = BufReader::new(conn.try_clone().unwrap());
                let mut line = String::new();
                if reader.read_line(&mut line).is_err() {
                    return;
                }
                let target = line.split_whitespace().nth(1).unwrap_or("/").to_string();
                let mut auth = None;
                loop {
                    let mut h = String::new();
                    if reader.read_line(&mut h).is_err() || h.trim().is_empty() {
                        break;
                    }
                    if let Some((k, v)) = h.split_once(':') {
                        if k.eq_ignore_ascii_case("authorization") {
                            auth = Some(v.trim().to_string());
                        }
                    }
                }
                let (code, ctype, body, extra) = answer(&st, &b, &target, auth.as_deref());
                let head = format!(
                    "HTTP/1.1 {code} X\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n{extra}\r\n",
                    body.len()
                );
                let _ = conn.write_all(head.as_bytes());
                let _ = conn.write_all(&body);
            });
        }
    });
    Mock { base, state }
}

fn answer(st: &Mutex<State>, base: &str, target: &str, auth: Option<&str>) -> (u16, &'static str, Vec<u8>, String) {
    let mut s = st.lock().unwrap();
    let path = target.split('?').next().unwrap_or("").to_string();
    *s.by_path.entry(path.clone()).or_default() += 1;
    s.targets.push(target.to_string());
    if s.storm > 0 {
        s.storm -= 1;
        return (429, "text/plain", b"slow down".to_vec(), "Retry-After: 0\r\n".into());
    }
    let q = query(target);
    let json = |v: String| (200, "application/json", v.into_bytes(), String::new());
    if path == "/images" {
        if auth != Some(&format!("OAuth {KEY}")) {
            s.bad_auth += 1;
            return (401, "application/json", br#"{"error":{"message":"Invalid OAuth access token"}}"#.to_vec(), String::new());
        }
        let bb: Vec<f64> = q.get("bbox").map(|b| b.split(',').filter_map(|x| x.parse().ok()).collect()).unwrap_or_default();
        if bb.len() != 4 || !q.get("fields").is_some_and(|f| f.contains("thumb_2048_url")) {
            return (400, "application/json", br#"{"error":{"message":"bad request"}}"#.to_vec(), String::new());
        }
        let nth = s.images_answered;
        s.images_answered += 1;
        if s.malformed_request == Some(nth) {
            return (200, "application/json", b"{\"data\": [ {\"id\": ".to_vec(), String::new());
        }
        return json(mapillary_images(base, bb[0], bb[1], bb[2], bb[3]));
    }
    if let Some(id) = path.strip_prefix("/thumb/").and_then(|p| p.strip_suffix(".jpg")) {
        if s.broken_thumbs.contains(id) {
            return (404, "text/plain", b"gone".to_vec(), String::new());
        }
        return (200, "image/jpeg", jpeg(id.len() as u8), String::new());
    }
    if path == "/maps/api/streetview/metadata" {
        if q.get("key").map(String::as_str) != Some(KEY) {
            s.bad_auth += 1;
            return json(r#"{"status":"REQUEST_DENIED","error_message":"The provided API key is invalid."}"#.into());
        }
        if s.over_limit_once {
            s.over_limit_once = false;
            return json(r#"{"status":"OVER_QUERY_LIMIT"}"#.into());
        }
        let loc: Vec<f64> = q.get("location").map(|l| l.split(',').filter_map(|x| x.parse().ok()).collect()).unwrap_or_default();
        if loc.len() != 2 {
            return json(r#"{"status":"INVALID_REQUEST"}"#.into());
        }
        if s.no_pano.contains(&format!("{:.4},{:.4}", loc[0], loc[1])) {
            return json(r#"{"status":"ZERO_RESULTS"}"#.into());
        }
        // Panoramas every ~0.0002 deg of latitude: two plan points in one cell share one.
        let cell = (loc[0] / 0.0002).floor() as i64;
        return json(format!(
            r#"{{"copyright":"© Google","date":"2019-05","location":{{"lat":{},"lng":{}}},"pano_id":"PANO{cell}","status":"OK"}}"#,
            cell as f64 * 0.0002,
            loc[1]
        ));
    }
    if path == "/maps/api/streetview" {
        if q.get("key").map(String::as_str) != Some(KEY) {
            s.bad_auth += 1;
            return (403, "text/plain", b"forbidden".to_vec(), String::new());
        }
        let ok = ["pano", "size", "heading", "pitch", "fov"].iter().all(|k| q.contains_key(*k));
        if !ok {
            return (400, "text/plain", b"missing parameter".to_vec(), String::new());
        }
        return (200, "image/jpeg", jpeg(7), String::new());
    }
    (404, "text/plain", b"no such endpoint".to_vec(), String::new())
}
