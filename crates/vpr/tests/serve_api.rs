//! `vpr serve` over HTTP on a small real index (real images, real weights): the locate answer,
//! the image routes, metrics, and every error path — oversize, corrupt and bomb images, wrong
//! content types, bad parameters, unknown ids, path traversal, slow uploads, overload, timeouts.
//! After each batch of bad requests the server must still be alive and answering.

mod common;

use common::server::{Server, TOKYO_DB_ID, TOKYO_LAT, TOKYO_LON};
use common::shared;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};
use vpr_server::client::{blocking_request, multipart, Answer};

fn get(addr: SocketAddr, path: &str) -> Answer {
    blocking_request(addr, "GET", path, &[], Vec::new()).unwrap()
}

fn post(addr: SocketAddr, path: &str, content_type: &str, body: Vec<u8>) -> Answer {
    blocking_request(addr, "POST", path, &[("content-type", content_type)], body).unwrap()
}

/// The error code of a JSON error answer, checking its shape on the way.
fn error_code(a: &Answer) -> String {
    assert_eq!(a.header("content-type"), Some("application/json"), "{} {}", a.status, a.text());
    let j = a.json().unwrap();
    assert_eq!(j["error"]["status"].as_u64(), Some(a.status as u64), "{j}");
    assert!(!j["error"]["message"].as_str().unwrap_or("").is_empty(), "{j}");
    j["error"]["code"].as_str().unwrap().to_string()
}

/// Sends raw bytes and reads the answer until the server closes or `wait` passes.
fn raw(addr: SocketAddr, chunks: &[&[u8]], wait: Duration) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(wait)).unwrap();
    for c in chunks {
        // The server may answer (and close) before everything is sent; that is allowed.
        if s.write_all(c).is_err() {
            break;
        }
    }
    let mut out = Vec::new();
    let mut buf = [0u8; 8192];
    loop {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => {
                out.extend_from_slice(&buf[..n]);
                // One answer is enough: stop once its JSON body is complete.
                if out.windows(4).any(|w| w == b"\r\n\r\n") && out.ends_with(b"}}") {
                    break;
                }
            }
        }
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn status_of(http: &str) -> u16 {
    http.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0)
}

#[test]
fn locate_returns_the_place_and_its_evidence() {
    let mut srv = Server::start(&[]);
    let addr = srv.addr;

    let h = get(addr, "/healthz");
    assert_eq!(h.status, 200);
    let h = h.json().unwrap();
    assert_eq!(h["status"], "ok");
    assert_eq!(h["items"], 18);

    let items = get(addr, "/v1/items").json().unwrap();
    assert_eq!(items["count"], 18);
    assert_eq!(items["with_position"], 1);
    assert!(items["next_offset"].is_null() && items["items"].as_array().unwrap().len() == 18);
    // Pages of 5 walk the same list: every item once, in order.
    let (mut paged, mut at) = (Vec::new(), Some(0u64));
    while let Some(o) = at {
        let page = get(addr, &format!("/v1/items?offset={o}&limit=5")).json().unwrap();
        assert!(page["items"].as_array().unwrap().len() <= 5);
        paged.extend(page["items"].as_array().unwrap().iter().cloned());
        at = page["next_offset"].as_u64();
    }
    assert_eq!(&paged, items["items"].as_array().unwrap());
    assert_eq!(get(addr, "/v1/items?offset=99").json().unwrap()["items"].as_array().unwrap().len(), 0);
    let bad = get(addr, "/v1/items?limit=-1");
    assert_eq!((bad.status, error_code(&bad).as_str()), (400, "bad_request"));

    // The real phone photo, as the browser would send it.
    let photo = std::fs::read(shared("tokyo-pair/query/tokyo_query.jpg")).unwrap();
    let a = post(addr, "/v1/locate?top=5", "image/jpeg", photo.clone());
    assert_eq!(a.status, 200, "{}", a.text());
    let r = a.json().unwrap();
    assert_eq!(r["query"]["width"], 3264);
    // The photo's own EXIF GPS, and how far the estimate and the top match are from it.
    let gps = &r["query"]["gps"];
    assert!((gps["lat"].as_f64().unwrap() - TOKYO_LAT).abs() < 1e-6 && (gps["lon"].as_f64().unwrap() - TOKYO_LON).abs() < 1e-6, "{r}");
    assert!(gps["estimate_error_m"].as_f64().unwrap() < 1.0 && gps["top1_error_m"].as_f64().unwrap() < 1.0, "{r}");
    assert_eq!(r["top"], 5);
    let matches = r["matches"].as_array().unwrap();
    assert_eq!(matches.len(), 5);
    assert_eq!(matches[0]["id"], TOKYO_DB_ID, "the known match ranks first: {r}");
    assert_eq!(matches[0]["rank"], 1);
    let scores: Vec<f64> = matches.iter().map(|m| m["score"].as_f64().unwrap()).collect();
    assert!(scores.windows(2).all(|w| w[0] >= w[1]), "scores fall with rank: {scores:?}");
    assert!(scores[0] > scores[1] + 0.1, "the true match stands out: {scores:?}");
    let est = &r["estimate"];
    assert!((est["lat"].as_f64().unwrap() - TOKYO_LAT).abs() < 1e-6, "{est}");
    assert!((est["lon"].as_f64().unwrap() - TOKYO_LON).abs() < 1e-6, "{est}");
    assert!(est["radius_m"].as_f64().unwrap() > 0.0);
    let c = est["confidence"].as_f64().unwrap();
    assert!(c > 0.0 && c <= 1.0);
    assert!(matches[0]["distance_m"].as_f64().unwrap() < 1.0);
    assert!(matches[1].get("distance_m").is_none(), "an image without a position has no distance");
    for stage in ["decode", "features", "search", "request"] {
        assert!(r["timings_ms"][stage].as_f64().is_some(), "{stage}: {r}");
    }

    // The evidence: the matched image itself and its thumbnail, by the URLs the answer gives.
    let img = get(addr, matches[0]["image_url"].as_str().unwrap());
    assert_eq!(img.status, 200);
    assert_eq!(img.header("content-type"), Some("image/png"));
    assert_eq!(&img.body[..], &std::fs::read(shared("tokyo-pair/database/tokyo_db.png")).unwrap()[..]);
    let th = get(addr, matches[0]["thumbnail_url"].as_str().unwrap());
    assert_eq!(th.status, 200);
    let t = image::load_from_memory(&th.body).unwrap();
    assert_eq!((t.width(), t.height()), (256, 192));
    let th2 = get(addr, &format!("{}?size=64", matches[0]["thumbnail_url"].as_str().unwrap()));
    assert_eq!(image::load_from_memory(&th2.body).unwrap().width(), 64);

    // Multipart (a form upload) with top as a field: the same ranking.
    let small = common::server::tokyo_query_jpeg(1024);
    let (body, ct) = multipart("image", "q.jpg", "image/jpeg", &small, &[("top", "3")]);
    let m = post(addr, "/v1/locate", &ct, body);
    assert_eq!(m.status, 200, "{}", m.text());
    let m = m.json().unwrap();
    assert_eq!(m["matches"].as_array().unwrap().len(), 3);
    assert_eq!(m["matches"][0]["id"], TOKYO_DB_ID);
    assert!(m["query"].get("gps").is_none(), "a re-encoded photo without EXIF has no GPS: {m}");

    let page = get(addr, "/");
    assert_eq!(page.status, 200);
    assert!(page.header("content-type").unwrap().starts_with("text/html"));
    assert!(page.text().contains("<svg id=\"map\""));
    // The page may load nothing from elsewhere and may not be framed; every answer has an id.
    let csp = page.header("content-security-policy").unwrap_or("");
    assert!(csp.contains("default-src 'none'") && csp.contains("frame-ancestors 'none'") && csp.contains("connect-src 'self'"), "{csp}");
    assert!(csp.contains("img-src 'self' data: blob:;"), "no tile server configured, no other image origin: {csp}");
    // The map: its summary, and the one positioned image (Tokyo) in a box around the origin of
    // the plane (the database's mean position: that image).
    let summary = get(addr, "/v1/map").json().unwrap();
    assert_eq!((summary["count"].as_u64(), summary["with_position"].as_u64(), summary["plane"]["kind"].as_str()), (Some(18), Some(1), Some("geo")));
    assert!(summary["tiles"].is_null());
    let cells = get(addr, "/v1/map/points?bbox=-10,-10,10,10&cell=1").json().unwrap();
    assert_eq!(cells["ids"], serde_json::json!([TOKYO_DB_ID]), "{cells}");
    assert_eq!(cells["points"].as_array().unwrap().len(), 2);
    assert_eq!(cells["ordinals"].as_array().unwrap().len(), 1);
    assert_eq!(page.header("x-frame-options"), Some("DENY"));
    assert_eq!(page.header("x-content-type-options"), Some("nosniff"));
    let id_page = page.header("x-request-id").unwrap_or("").to_string();
    let id_health = get(addr, "/healthz").header("x-request-id").unwrap_or("").to_string();
    assert!(!id_page.is_empty() && !id_health.is_empty() && id_page != id_health, "{id_page} {id_health}");
    assert!(get(addr, "/healthz").header("content-security-policy").is_none(), "JSON answers need no page policy");
    // A client's own plain request id is kept (to follow a request across services); one that
    // could forge a log line is replaced.
    let mine = blocking_request(addr, "GET", "/healthz", &[("x-request-id", "client-42.a")], Vec::new()).unwrap();
    assert_eq!(mine.header("x-request-id"), Some("client-42.a"));
    let forged = blocking_request(addr, "GET", "/healthz", &[("x-request-id", "x request\"id")], Vec::new()).unwrap();
    assert!(forged.header("x-request-id").is_some_and(|v| v != "x request\"id" && !v.contains(' ')));

    let metrics = get(addr, "/metrics");
    assert!(metrics.header("content-type").unwrap().starts_with("text/plain; version=0.0.4"));
    let t = metrics.text();
    assert!(t.contains("vpr_http_requests_total{route=\"/v1/locate\",method=\"POST\",status=\"200\"} 2"), "{t}");
    assert!(t.contains("vpr_http_request_duration_seconds_count{route=\"/v1/locate\"} 2"), "{t}");
    assert!(t.contains("vpr_locate_stage_seconds_count{stage=\"features\"} 2"), "{t}");
    assert!(t.contains("vpr_index_items 18"), "{t}");
    assert!(srv.alive());
}

/// A PNG of `w` x `h` pixels of one colour: a few kilobytes that decode to w*h*3 bytes.
fn flat_png(w: u32, h: u32) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(w, h, image::Rgb([90, 120, 150]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// A valid PNG declaring 30000 x 30000 pixels with almost no data:
/// it must be refused from the header, before a byte is allocated for pixels.
fn png_header_bomb() -> Vec<u8> {
    let mut b = b"\x89PNG\r\n\x1a\n\0\0\0\x0d".to_vec();
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend_from_slice(&30000u32.to_be_bytes());
    ihdr.extend_from_slice(&30000u32.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    b.extend_from_slice(&ihdr);
    b.extend_from_slice(&crc32fast::hash(&ihdr).to_be_bytes());
    // A tiny IDAT (zlib stream of ten zero bytes) and IEND, so the header parses like a real file.
    for (kind, body) in [(&b"IDAT"[..], &[0x78, 0x9c, 0x63, 0x60, 0x80, 0, 0, 0, 0x0a, 0, 1][..]), (&b"IEND"[..], &[][..])] {
        b.extend_from_slice(&(body.len() as u32).to_be_bytes());
        let mut chunk = kind.to_vec();
        chunk.extend_from_slice(body);
        b.extend_from_slice(&chunk);
        b.extend_from_slice(&crc32fast::hash(&chunk).to_be_bytes());
    }
    b
}

#[test]
fn every_bad_request_is_a_json_error_and_the_server_lives_on() {
    let mut srv = Server::start(&["--max-upload-mb", "1", "--max-megapixels", "10"]);
    let addr = srv.addr;
    let photo = std::fs::read(shared("tokyo-pair/query/tokyo_query.jpg")).unwrap();
    let small = std::fs::read(shared("sf-toy/queries/q1.jpg")).unwrap();
    let bomb = flat_png(4000, 4000);
    assert!(bomb.len() < 1 << 20, "the 16 MP PNG is small on the wire ({} bytes)", bomb.len());
    // A form with only a text field: no file, no image.
    let no_image = b"--B0undary\r\nContent-Disposition: form-data; name=\"top\"\r\n\r\n3\r\n--B0undary--\r\n".to_vec();
    let mp_ct = "multipart/form-data; boundary=B0undary".to_string();
    let (_, mp_ct2) = multipart("image", "q.jpg", "image/jpeg", &small, &[]);

    // (what, content type, path, body, status, code, words the message must contain)
    type Case<'a> = (&'a str, &'a str, &'a str, Vec<u8>, u16, &'a str, &'a str);
    let cases: Vec<Case> = vec![
        ("oversize photo", "image/jpeg", "/v1/locate", photo.clone(), 413, "too_large", "limit of 1048576 bytes"),
        ("truncated JPEG", "image/jpeg", "/v1/locate", small[..small.len() / 2].to_vec(), 400, "bad_image", "truncated JPEG"),
        ("text sent as a JPEG", "image/jpeg", "/v1/locate", b"this is not a photo\n".to_vec(), 400, "bad_image", "not a recognised image"),
        ("empty body", "image/jpeg", "/v1/locate", Vec::new(), 400, "bad_image", "empty"),
        ("PNG header of 30000x30000", "image/png", "/v1/locate", png_header_bomb(), 400, "bad_image", "30000x30000"),
        ("16 MP PNG of 150 KB (decompression bomb)", "image/png", "/v1/locate", bomb, 400, "bad_image", "4000x4000, over the limit"),
        ("PNG signature, garbage after", "image/png", "/v1/locate", b"\x89PNG\r\n\x1a\n garbage garbage".to_vec(), 400, "bad_image", "PNG"),
        ("text/plain", "text/plain", "/v1/locate", small.clone(), 415, "unsupported_media_type", "text/plain"),
        ("JSON", "application/json", "/v1/locate", b"{\"image\":1}".to_vec(), 415, "unsupported_media_type", "application/json"),
        ("form-urlencoded", "application/x-www-form-urlencoded", "/v1/locate", small.clone(), 415, "unsupported_media_type", "multipart"),
        ("GIF", "image/gif", "/v1/locate", b"GIF89a".to_vec(), 415, "unsupported_media_type", "image/gif"),
        ("multipart without an image", &mp_ct, "/v1/locate", no_image, 400, "bad_request", "no \"image\" field"),
        ("multipart without a boundary", "multipart/form-data", "/v1/locate", small.clone(), 400, "bad_request", "boundary"),
        ("multipart body that is not multipart", &mp_ct2, "/v1/locate", small.clone(), 400, "bad_request", "multipart"),
        ("top=0", "image/jpeg", "/v1/locate?top=0", small.clone(), 400, "bad_request", "top must be"),
        ("top=abc", "image/jpeg", "/v1/locate?top=abc", small.clone(), 400, "bad_request", "top must be"),
        ("top=1000", "image/jpeg", "/v1/locate?top=1000", small.clone(), 400, "bad_request", "1..=100"),
    ];
    // The map's cells: a malformed box or cell is a 400 naming what is wrong.
    for (q, words) in [
        ("/v1/map/points", "needs bbox"),
        ("/v1/map/points?bbox=1,2,3&cell=1", "four numbers"),
        ("/v1/map/points?bbox=a,b,c,d&cell=1", "numbers"),
        ("/v1/map/points?bbox=0,0,-1,1&cell=1", "x0 < x1"),
        ("/v1/map/points?bbox=0,0,1,1&cell=0", "positive"),
        ("/v1/map/points?bbox=0,0,1e9,1e9&cell=1", "cells is more than"),
        ("/v1/map/points?bbox=0,0,1,1&cell=1&zoom=3", "unknown parameter"),
    ] {
        let a = get(addr, q);
        assert_eq!((a.status, error_code(&a).as_str()), (400, "bad_request"), "{q}: {}", a.text());
        assert!(a.text().contains(words), "{q}: {}", a.text());
    }
    for (what, ct, path, body, status, code, words) in cases {
        let a = post(addr, path, ct, body);
        assert_eq!(a.status, status, "{what}: {}", a.text());
        assert_eq!(error_code(&a), code, "{what}");
        let msg = a.json().unwrap()["error"]["message"].as_str().unwrap().to_string();
        assert!(msg.to_lowercase().contains(&words.to_lowercase()), "{what}: {msg:?} should say {words:?}");
    }

    // Declared far beyond the limit: refused from the header, without reading the body.
    let http = raw(addr, &[b"POST /v1/locate HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: 1000000000\r\n\r\n"], Duration::from_secs(10));
    assert_eq!(status_of(&http), 413, "{http}");
    assert!(http.contains("\"too_large\""), "{http}");
    // Chunked, no length: counted while it streams in, refused once past the limit.
    let chunk = vec![b'x'; 256 << 10];
    let mut framed = format!("{:x}\r\n", chunk.len()).into_bytes();
    framed.extend_from_slice(&chunk);
    framed.extend_from_slice(b"\r\n");
    let head: &[u8] = b"POST /v1/locate HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nTransfer-Encoding: chunked\r\n\r\n";
    let http = raw(addr, &[head, &framed, &framed, &framed, &framed, &framed, &framed, b"0\r\n\r\n"], Duration::from_secs(10));
    assert_eq!(status_of(&http), 413, "{http}");

    // Ids only: unknown ids, and every path-like string, are simply not found; no file leaks.
    let db1 = shared("sf-toy/database/db1.jpg");
    let abs = vpr_server::encode_id(&std::fs::canonicalize(&db1).unwrap().display().to_string());
    let traversal = [
        "/v1/images/no-such-image".to_string(),
        "/v1/images/..%2F..%2F..%2F..%2Fetc%2Fpasswd".into(),
        "/v1/images/%2e%2e%2f%2e%2e%2f%2e%2e%2fetc%2fpasswd".into(),
        "/v1/images/../../../../etc/passwd".into(),
        "/v1/images/%2Fetc%2Fpasswd".into(),
        "/v1/images/..%5C..%5Cwindows%5Cwin.ini".into(),
        "/v1/images/db1.jpg%00.png".into(),
        format!("/v1/images/{abs}"),
        "/v1/images/..%2F..%2Fetc%2Fpasswd/thumbnail".into(),
        "/v1/images/../db1.jpg/thumbnail".into(),
        "/../../etc/passwd".into(),
        "/v1/images/%ff%fe".into(),
    ];
    for p in &traversal {
        let a = get(addr, p);
        assert!(a.status == 404 || a.status == 400, "{p}: {} {}", a.status, a.text());
        let code = error_code(&a);
        assert!(code == "not_found" || code == "bad_request", "{p}: {code}");
        assert!(!a.text().contains("root:"), "{p} leaked a file");
        assert!(a.header("content-type") == Some("application/json"), "{p}");
    }
    // The real ids still work, including through the thumbnail route.
    assert_eq!(get(addr, "/v1/images/db1.jpg").status, 200);
    assert_eq!(get(addr, "/v1/images/db1.jpg/thumbnail").status, 200);
    let bad_size = get(addr, "/v1/images/db1.jpg/thumbnail?size=100000");
    assert_eq!((bad_size.status, error_code(&bad_size).as_str()), (400, "bad_request"));

    let a = get(addr, "/v1/locate");
    assert_eq!(a.status, 405);
    let a = get(addr, "/no/such/route");
    assert_eq!((a.status, error_code(&a).as_str()), (404, "not_found"));

    // Still alive, still answering, and the errors were counted by kind.
    assert!(srv.alive(), "{}", srv.log.lock().unwrap());
    assert_eq!(get(addr, "/healthz").status, 200);
    let ok = post(addr, "/v1/locate?top=2", "image/jpeg", small.clone());
    assert_eq!(ok.status, 200, "{}", ok.text());
    let m = get(addr, "/metrics").text();
    for code in ["too_large", "bad_image", "unsupported_media_type", "bad_request"] {
        assert!(m.contains(&format!("vpr_http_errors_total{{route=\"/v1/locate\",code=\"{code}\"}}")), "{code}: {m}");
    }
    assert!(m.contains("vpr_http_errors_total{route=\"/v1/images/{id}\",code=\"not_found\"}"), "{m}");
    assert!(m.contains("vpr_http_requests_total{route=\"/v1/locate\",method=\"POST\",status=\"413\"} 3"), "{m}");
}

#[test]
fn overload_and_timeouts_are_answered_not_queued_forever() {
    // One worker, one waiting place, a quarter-second deadline: an 8 MP photo takes longer
    // than that to decode and describe on any CPU, so a burst meets every limit.
    let mut srv = Server::start(&["--workers", "1", "--queue", "1", "--timeout-s", "0.25"]);
    let addr = srv.addr;

    // An upload that stops arriving: 408 once the deadline passes, not a hung connection.
    let t = Instant::now();
    let http = raw(
        addr,
        &[b"POST /v1/locate HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: 100000\r\n\r\n\xff\xd8\xff"],
        Duration::from_secs(10),
    );
    assert_eq!(status_of(&http), 408, "{http}");
    assert!(http.contains("\"upload_timeout\""), "{http}");
    assert!(t.elapsed() < Duration::from_secs(5));

    let photo = std::fs::read(shared("tokyo-pair/query/tokyo_query.jpg")).unwrap();
    let burst: Vec<_> = (0..6)
        .map(|_| {
            let photo = photo.clone();
            std::thread::spawn(move || post(addr, "/v1/locate", "image/jpeg", photo))
        })
        .collect();
    let answers: Vec<Answer> = burst.into_iter().map(|h| h.join().unwrap()).collect();
    let mut codes = Vec::new();
    for a in &answers {
        assert!(a.status == 200 || a.status == 503, "{} {}", a.status, a.text());
        if a.status == 503 {
            let code = error_code(a);
            if code == "overloaded" {
                assert_eq!(a.header("retry-after"), Some("1"));
            }
            codes.push(code);
        }
    }
    assert!(codes.iter().any(|c| c == "overloaded"), "a burst of 6 against 1 worker + 1 place is refused: {codes:?}");
    assert!(codes.iter().any(|c| c == "timeout"), "a quarter-second deadline is missed: {codes:?}");

    assert!(srv.alive());
    let h = get(addr, "/healthz");
    assert_eq!(h.status, 200);
    let m = get(addr, "/metrics").text();
    assert!(m.contains("code=\"overloaded\""), "{m}");
    assert!(m.contains("code=\"timeout\""), "{m}");
}

/// SIGTERM drains: a request whose upload is half sent when the signal arrives is still read,
/// located and answered in full; new connections are no longer accepted; then the process exits
/// cleanly (status 0), saying it stopped.
#[test]
fn sigterm_answers_the_request_in_flight_then_exits() {
    let mut srv = Server::start(&[]);
    let addr = srv.addr;
    let photo = common::server::tokyo_query_jpeg(800);
    let mut conn = TcpStream::connect(addr).unwrap();
    conn.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let head = format!("POST /v1/locate?top=3 HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", photo.len());
    conn.write_all(head.as_bytes()).unwrap();
    let half = photo.len() / 2;
    conn.write_all(&photo[..half]).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    srv.terminate();
    std::thread::sleep(Duration::from_millis(500));
    assert!(srv.alive(), "the server waits for the request in flight");
    // While it drains, it takes no new connections (or closes them unanswered).
    let refused = match TcpStream::connect_timeout(&addr, Duration::from_secs(2)) {
        Err(_) => true,
        Ok(mut c) => {
            c.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
            let _ = c.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
            let mut buf = [0u8; 64];
            !matches!(c.read(&mut buf), Ok(n) if n > 0)
        }
    };
    assert!(refused, "a new connection is not served after SIGTERM");
    conn.write_all(&photo[half..]).unwrap();
    let mut answer = Vec::new();
    conn.read_to_end(&mut answer).unwrap();
    let answer = String::from_utf8_lossy(&answer).into_owned();
    assert_eq!(status_of(&answer), 200, "{answer}");
    let body = &answer[answer.find("\r\n\r\n").unwrap() + 4..];
    let v: serde_json::Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {body}"));
    assert_eq!(v["matches"][0]["id"], TOKYO_DB_ID, "{v}");
    let st = srv.wait_exit(Duration::from_secs(20)).expect("exits once the request is answered");
    assert!(st.success(), "exit status {st:?}");
    assert!(srv.log.lock().unwrap().contains("vpr serve: stopped"), "{}", srv.log.lock().unwrap());
}

/// With an API key, every route but the page and /healthz needs it (bearer token, X-Api-Key or
/// the page's cookie), a missing or wrong key is a 401 that says which; CORS stays closed (no
/// cross-origin grant, with or without a key); and a non-loopback address or a weak key is
/// refused at start.
#[test]
fn an_api_key_guards_every_route_but_the_page_and_health() {
    let dir = tempfile::tempdir().unwrap();
    let key = "k3y-for-the-test-0123456789";
    let key_file = dir.path().join("key.txt");
    std::fs::write(&key_file, format!("{key}\n")).unwrap();
    let srv = Server::start(&["--api-key-file", key_file.to_str().unwrap()]);
    let addr = srv.addr;
    let with = |path: &str, h: &[(&str, &str)]| blocking_request(addr, "GET", path, h, Vec::new()).unwrap();
    let bearer = format!("Bearer {key}");
    let cookie = format!("theme=dark; vpr_api_key={key}");
    for path in ["/v1/map", "/v1/items", "/v1/map/points?bbox=-1,-1,1,1&cell=1", "/v1/images/tokyo_db.png/thumbnail", "/metrics", "/no/such/route"] {
        let a = with(path, &[]);
        assert_eq!((a.status, error_code(&a).as_str()), (401, "unauthorized"), "{path}: {}", a.text());
        assert!(a.text().contains("no API key given") && a.header("www-authenticate").is_some(), "{path}: {}", a.text());
        let wrong = with(path, &[("x-api-key", "not-the-key-at-all-000")]);
        assert!(wrong.status == 401 && wrong.text().contains("wrong API key"), "{path}: {}", wrong.text());
        for h in [("authorization", bearer.as_str()), ("x-api-key", key), ("cookie", cookie.as_str())] {
            let ok = with(path, &[h]);
            assert_ne!(ok.status, 401, "{path} with {}: {}", h.0, ok.text());
        }
    }
    assert_eq!(with("/", &[]).status, 200, "the page opens (it asks for the key)");
    assert_eq!(with("/healthz", &[]).status, 200, "health checks need no secret");
    // A locate without the key is refused before its upload is read.
    let photo = common::server::tokyo_query_jpeg(400);
    let a = post(addr, "/v1/locate", "image/jpeg", photo.clone());
    assert_eq!(a.status, 401, "{}", a.text());
    let a = blocking_request(addr, "POST", "/v1/locate", &[("content-type", "image/jpeg"), ("authorization", &bearer)], photo).unwrap();
    assert_eq!(a.status, 200, "{}", a.text());
    // CORS: no grant to another origin, preflight or not.
    let evil = [("origin", "https://evil.example"), ("x-api-key", key)];
    assert!(with("/v1/map", &evil).header("access-control-allow-origin").is_none());
    let pre = blocking_request(addr, "OPTIONS", "/v1/locate", &[("origin", "https://evil.example"), ("access-control-request-method", "POST")], Vec::new()).unwrap();
    assert!(pre.header("access-control-allow-origin").is_none() && pre.status >= 400, "{} {:?}", pre.status, pre.text());
    drop(srv);

    // Refused at start: another machine's reach without --allow-remote; a short key.
    let index = common::server::index();
    let o = common::vpr().args(["serve", "--index"]).arg(index).args(["--addr", "0.0.0.0:0"]).output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--allow-remote"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = common::vpr().args(["serve", "--index"]).arg(index).args(["--addr", "0.0.0.0:0", "--allow-remote"]).env("VPR_API_KEY", "short").output().unwrap();
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("at least 16 characters"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// SIGHUP reloads a grown index without downtime: `vpr index add` commits 10 more images to the
/// index the service is answering from; after the signal the service lists and serves them, and
/// a client that kept asking all along never got an error.
#[test]
fn sighup_reloads_a_grown_index_while_serving() {
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("index");
    std::fs::create_dir_all(&copy).unwrap();
    for e in std::fs::read_dir(common::server::index()).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() && p.file_name().unwrap() != "writer.lock" {
            std::fs::copy(&p, copy.join(p.file_name().unwrap())).unwrap();
        }
    }
    let srv = Server::start_with(&copy, &[]);
    let addr = srv.addr;
    let items = || get(addr, "/healthz").json().unwrap()["items"].as_u64().unwrap();
    assert_eq!(items(), 18);
    // A client that keeps asking for the map and the item list during everything below.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let asker = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let (mut n, mut failures) = (0, Vec::new());
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                for path in ["/v1/map", "/v1/items", "/v1/map/points?bbox=-50,-50,50,50&cell=1"] {
                    let a = get(addr, path);
                    if a.status != 200 {
                        failures.push(format!("{path}: {} {}", a.status, a.text()));
                    }
                    n += 1;
                }
            }
            (n, failures)
        })
    };
    let o = common::vpr().args(["index", "add", "--index"]).arg(&copy).arg("--images").arg(shared("gardens-point-mini/ref")).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(items(), 18, "the service answers from what it opened until told to reload");
    srv.signal("HUP");
    let t = Instant::now();
    while items() != 28 {
        assert!(t.elapsed() < Duration::from_secs(60), "not reloaded: {}", srv.log.lock().unwrap());
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(300));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (asked, failures) = asker.join().unwrap();
    assert!(failures.is_empty() && asked > 10, "{asked} requests, failures: {failures:?}");
    assert!(srv.log.lock().unwrap().contains("reloaded the index: 28 images (was 18)"), "{}", srv.log.lock().unwrap());
    // The new images are served, and a query still finds the Tokyo place.
    let list = get(addr, "/v1/items").json().unwrap();
    let new_id = list["items"].as_array().unwrap().iter().map(|i| i["id"].as_str().unwrap().to_string()).find(|id| id == "0.jpg").unwrap();
    let thumb = get(addr, &format!("/v1/images/{}/thumbnail", vpr_server::encode_id(&new_id)));
    assert_eq!(thumb.status, 200, "{new_id}: {}", thumb.text());
    let m = post(addr, "/v1/locate?top=3", "image/jpeg", common::server::tokyo_query_jpeg(640)).json().unwrap();
    assert_eq!(m["matches"][0]["id"], TOKYO_DB_ID, "{m}");
}
