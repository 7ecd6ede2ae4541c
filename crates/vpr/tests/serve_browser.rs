//! End to end in a real browser: headless Chromium (Debian package `chromium`), driven through the
//! DevTools protocol.
//!
//! 1. The page of `vpr serve` on the small real index: first a broken file (the page must show
//!    the server's error), then the Tokyo 24/7 phone photo through the file input; the top match
//!    and the estimate on the page are checked against the API, the map is zoomed, then two
//!    photos are chosen at once (a Lund street photo with EXIF GPS and the Tokyo photo again):
//!    both are located one after the other and the Lund one shows its error against its GPS. A
//!    screenshot goes to target/tmp/serve-browser.png.
//! 2. The map at city scale: an index of 259,040 entries at the Daejeon520 panorama positions
//!    (32,380 panoramas x 8 yaws, the paper's city; the descriptors are synthetic: the map only
//!    needs positions), built with `vpr index build --descriptors`, with a local tile server
//!    behind `--tiles`: the first draw and each pan and zoom, measured in the page from the view
//!    change to the canvas drawn with the server's fresh cells, stay under 200 ms.
//!
//! Skips (with a message) only when no Chromium is installed; `VPR_CHROMIUM` names another binary.

mod common;

use common::server::{Server, TOKYO_DB_ID, TOKYO_LAT};
use common::shared;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

fn find_chromium() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("VPR_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in ["chromium", "chromium-browser", "google-chrome", "google-chrome-stable"] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

struct Browser {
    child: Child,
    ws: WebSocket<MaybeTlsStream<TcpStream>>,
    next_id: u64,
    session: Option<String>,
    _profile: tempfile::TempDir,
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Browser {
    fn launch(bin: &PathBuf) -> Browser {
        let profile = tempfile::tempdir().unwrap();
        let mut child = Command::new(bin)
            .args([
                "--headless=new",
                // Tests run as root in CI, where Chromium's sandbox cannot start.
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-extensions",
                "--remote-debugging-port=0",
                "--window-size=1280,1100",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start chromium");
        // Chromium prints "DevTools listening on ws://127.0.0.1:PORT/devtools/browser/ID".
        let stderr = child.stderr.take().unwrap();
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut seen = String::new();
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                if let Some(i) = line.find("ws://") {
                    let _ = tx.send(Ok(line[i..].trim().to_string()));
                }
                seen.push_str(&line);
                seen.push('\n');
            }
            let _ = tx.send(Err(seen));
        });
        let url = match rx.recv_timeout(Duration::from_secs(60)) {
            Ok(Ok(u)) => u,
            Ok(Err(log)) => panic!("chromium exited before opening DevTools:\n{log}"),
            Err(_) => panic!("chromium did not open DevTools within 60 s"),
        };
        let (mut ws, _) = tungstenite::connect(url.as_str()).expect("connect to DevTools");
        if let MaybeTlsStream::Plain(s) = ws.get_mut() {
            s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        }
        Browser { child, ws, next_id: 0, session: None, _profile: profile }
    }

    /// One DevTools command; events arriving meanwhile are skipped.
    fn call(&mut self, method: &str, params: Value) -> Value {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({ "id": id, "method": method, "params": params });
        if let Some(s) = &self.session {
            msg["sessionId"] = json!(s);
        }
        self.ws.send(Message::text(msg.to_string())).expect("send to DevTools");
        loop {
            let m = self.ws.read().unwrap_or_else(|e| panic!("{method}: DevTools connection: {e}"));
            let Message::Text(t) = m else { continue };
            let v: Value = serde_json::from_str(t.as_str()).unwrap();
            if v["id"].as_u64() == Some(id) {
                if let Some(e) = v.get("error") {
                    panic!("{method} failed: {e}");
                }
                return v["result"].clone();
            }
        }
    }

    /// Evaluates a JS expression in the page and returns its value.
    fn eval(&mut self, expr: &str) -> Value {
        let r = self.call("Runtime.evaluate", json!({ "expression": expr, "returnByValue": true, "awaitPromise": true }));
        if let Some(ex) = r.get("exceptionDetails") {
            panic!("{expr}: {ex}");
        }
        r["result"]["value"].clone()
    }

    /// Polls `expr` until it is truthy; returns every distinct value of `track` seen meanwhile.
    fn wait_for(&mut self, expr: &str, track: &str, timeout: Duration) -> Vec<Value> {
        let t = Instant::now();
        let mut seen: Vec<Value> = Vec::new();
        loop {
            let v = self.eval(track);
            if seen.last() != Some(&v) {
                seen.push(v);
            }
            if self.eval(expr).as_bool() == Some(true) {
                return seen;
            }
            if t.elapsed() > timeout {
                let status = self.eval("document.getElementById('status').textContent");
                panic!("timed out waiting for {expr}; seen {seen:?}; page status: {status}");
            }
            std::thread::sleep(Duration::from_millis(40));
        }
    }

    fn choose_file(&mut self, path: &std::path::Path) {
        self.choose_files(&[path]);
    }

    fn choose_files(&mut self, paths: &[&std::path::Path]) {
        let doc = self.call("DOM.getDocument", json!({ "depth": 0 }));
        let input = self.call("DOM.querySelector", json!({ "nodeId": doc["root"]["nodeId"], "selector": "#file" }));
        // Exactly what choosing files in the dialog does: sets the input's files and fires change.
        let files: Vec<String> = paths.iter().map(|p| p.display().to_string()).collect();
        self.call("DOM.setFileInputFiles", json!({ "nodeId": input["nodeId"], "files": files }));
    }

    /// Navigates a fresh target of the given size to the page of `addr`.
    fn navigate(&mut self, addr: std::net::SocketAddr, width: u32, height: u32) {
        let target = self.call("Target.createTarget", json!({ "url": "about:blank" }));
        let attached = self.call("Target.attachToTarget", json!({ "targetId": target["targetId"], "flatten": true }));
        self.session = attached["sessionId"].as_str().map(String::from);
        self.call("Emulation.setDeviceMetricsOverride", json!({ "width": width, "height": height, "deviceScaleFactor": 1, "mobile": false }));
        self.call("Page.enable", json!({}));
        self.call("Runtime.enable", json!({}));
        self.call("Page.navigate", json!({ "url": format!("http://{addr}/") }));
    }

    /// [`Browser::navigate`], then waits until the page has the database and its map drawn.
    fn open(&mut self, addr: std::net::SocketAddr, width: u32, height: u32) {
        self.navigate(addr, width, height);
        self.wait_for("!!(window.vprState && window.vprState.ready && window.vprState.map.settled)", "document.readyState", Duration::from_secs(60));
    }
}

/// The two tests take turns: the city test measures milliseconds, which the other test's CNN
/// work on the same two cores would distort.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Chromium, or None when the test may skip (not in CI).
fn chromium_or_skip() -> Option<PathBuf> {
    let bin = find_chromium();
    if bin.is_none() {
        // CI installs Chromium (.ci/run), so there a missing browser is a failure, not a skip.
        assert!(std::env::var_os("CI").is_none(), "CI is set but no Chromium is installed (.ci/run installs Debian's `chromium`)");
        eprintln!("SKIPPED: no Chromium found (install Debian's `chromium` package, or set VPR_CHROMIUM)");
    }
    bin
}

#[test]
fn the_page_locates_a_photo_and_draws_the_estimate() {
    let Some(bin) = chromium_or_skip() else { return };
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let srv = Server::start(&[]);
    // Canonical: Chromium cannot read a chosen file through a path with `..` in it.
    let photo = std::fs::canonicalize(shared("tokyo-pair/query/tokyo_query.jpg")).unwrap();

    // What the API says, to compare the page with.
    let api = vpr_server::client::blocking_request(
        srv.addr,
        "POST",
        "/v1/locate?top=10",
        &[("content-type", "image/jpeg")],
        std::fs::read(&photo).unwrap(),
    )
    .unwrap()
    .json()
    .unwrap();
    assert_eq!(api["matches"][0]["id"], TOKYO_DB_ID);

    let mut b = Browser::launch(&bin);
    b.open(srv.addr, 1280, 1100);
    let dbinfo = b.eval("document.getElementById('dbinfo').textContent");
    assert_eq!(dbinfo, "18 database images, 1 with GPS", "{dbinfo}");
    assert_eq!(b.eval("window.vprState.map.points + window.vprState.map.clusters"), 1, "the one positioned image is on the map");
    assert_eq!(b.eval("window.vprState.map.tiles.requested"), 0, "no tile server configured, none asked");

    // A broken file: the page shows the server's error, by name.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("holiday.jpg");
    std::fs::write(&bad, b"this is a text file, not a photo\n").unwrap();
    b.choose_file(&bad);
    b.wait_for("window.vprState.phase === 'error'", "window.vprState.phase", Duration::from_secs(30));
    let status = b.eval("document.getElementById('status').textContent").as_str().unwrap().to_string();
    assert!(status.contains("not a recognised image"), "{status}");
    assert_eq!(b.eval("document.getElementById('status').className"), "error");

    // The real photo.
    b.choose_file(&photo);
    let phases = b.wait_for("window.vprState.phase === 'done'", "window.vprState.phase", Duration::from_secs(120));
    assert!(phases.contains(&json!("locating")), "progress is shown while the query runs: {phases:?}");
    b.wait_for(
        "[...document.querySelectorAll('#matches img')].every(i => i.complete && i.naturalWidth > 0)",
        "document.querySelectorAll('#matches img').length",
        Duration::from_secs(30),
    );
    let page = b.eval(
        "JSON.stringify({
            ids: [...document.querySelectorAll('#matches .match')].map(e => e.dataset.id),
            best: document.querySelector('#matches .match.best').dataset.id,
            bestText: document.querySelector('#matches .match.best .meta').innerText,
            estShown: getComputedStyle(document.getElementById('estimate')).display,
            estLat: parseFloat(document.getElementById('estimate').dataset.lat),
            estLon: parseFloat(document.getElementById('estimate').dataset.lon),
            latText: document.getElementById('est-lat').textContent,
            radiusText: document.getElementById('est-radius').textContent,
            mapEstimate: !!document.getElementById('map-estimate'),
            mapRadius: parseFloat(document.getElementById('map-radius').getAttribute('r')),
            hits: document.querySelectorAll('#map circle.hit').length,
            queryShown: document.getElementById('query-img').naturalWidth,
            status: document.getElementById('status').textContent,
            gpsShown: !document.getElementById('est-gps').hidden,
            gpsText: document.getElementById('est-gps').textContent,
            errorText: document.getElementById('est-error').textContent,
            mapTruth: !!document.getElementById('map-truth'),
            timings: document.getElementById('timings').textContent,
        })",
    );
    let page: Value = serde_json::from_str(page.as_str().unwrap()).unwrap();
    let api_ids: Vec<&str> = api["matches"].as_array().unwrap().iter().map(|m| m["id"].as_str().unwrap()).collect();
    let page_ids: Vec<&str> = page["ids"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(page_ids, api_ids, "the page lists the API's matches in order");
    assert_eq!(page["best"], TOKYO_DB_ID);
    assert!(page["bestText"].as_str().unwrap().contains("distance 0 m"), "{page}");
    assert_eq!(page["estShown"], "block");
    let (lat, lon) = (api["estimate"]["lat"].as_f64().unwrap(), api["estimate"]["lon"].as_f64().unwrap());
    assert!((page["estLat"].as_f64().unwrap() - lat).abs() < 1e-9 && (page["estLon"].as_f64().unwrap() - lon).abs() < 1e-9, "{page}");
    assert_eq!(page["latText"], format!("{lat:.6}°"));
    assert!(page["radiusText"].as_str().unwrap().starts_with("± "), "{page}");
    assert!(page["mapEstimate"].as_bool().unwrap(), "the estimate is drawn on the map");
    assert_eq!(page["hits"], 1, "the positioned match is drawn on the map");
    assert_eq!(page["queryShown"], 3264, "the photo is shown beside its matches");
    assert!(page["status"].as_str().unwrap().starts_with("10 matches in"), "{page}");
    // The phone photo carries EXIF GPS: the page shows it, the estimate's error against it (the
    // Tokyo database image is placed at that GPS, so 0 m) and marks it on the map.
    let gps = &api["query"]["gps"];
    assert!((gps["lat"].as_f64().unwrap() - TOKYO_LAT).abs() < 1e-6 && gps["estimate_error_m"].as_f64().unwrap() < 1.0, "{api}");
    assert!(page["gpsShown"].as_bool().unwrap() && page["gpsText"].as_str().unwrap().contains(&format!("{TOKYO_LAT:.6}")), "{page}");
    assert_eq!(page["errorText"], "estimate 0 m off, top match 0 m", "{page}");
    assert!(page["mapTruth"].as_bool().unwrap(), "the photo's GPS is drawn on the map");
    let timings = page["timings"].as_str().unwrap();
    assert!(["decode", "features", "pool", "search", "ms on the server"].iter().all(|k| timings.contains(k)), "per-stage timings: {timings}");
    // The map from the keyboard: focus it, zoom in with '+', fit with '0'.
    let k0 = b.eval("document.getElementById('map').focus(); document.activeElement.id");
    assert_eq!(k0, "map", "the map takes keyboard focus");
    let key = |k: &str| format!("document.getElementById('map').dispatchEvent(new KeyboardEvent('keydown', {{ key: '{k}', bubbles: true }})); parseFloat(document.getElementById('map-radius').getAttribute('r'))");
    let kr0 = b.eval(&key("0")).as_f64().unwrap();
    let kr1 = b.eval(&key("+")).as_f64().unwrap();
    assert!(kr1 > kr0 * 1.4, "'+' zooms in: {kr0} -> {kr1}");
    assert!((b.eval(&key("0")).as_f64().unwrap() - kr0).abs() < 1e-6, "'0' fits again");
    // A marker leads to its card.
    let focused = b.eval("document.querySelector('#map circle.hit').dispatchEvent(new MouseEvent('click', { bubbles: true })); document.querySelector('#matches .match.focus').dataset.id");
    assert_eq!(focused, TOKYO_DB_ID);

    // Zoom: the radius circle grows with the scale; fit brings it back.
    let r0 = page["mapRadius"].as_f64().unwrap();
    let r1 = b.eval("document.getElementById('zoom-in').click(); parseFloat(document.getElementById('map-radius').getAttribute('r'))");
    assert!(r1.as_f64().unwrap() > r0 * 1.4, "zoom in: {r0} -> {r1}");
    let r2 = b.eval("document.getElementById('zoom-fit').click(); parseFloat(document.getElementById('map-radius').getAttribute('r'))");
    assert!((r2.as_f64().unwrap() - r0).abs() < 1e-6, "fit: {r0} -> {r2}");

    // Two photos at once: located one after the other, each listed with its answer; the Lund
    // street photo carries EXIF GPS, so its error against it is shown (thousands of km: the
    // index holds San Francisco and Tokyo, and the page says so rather than hiding it).
    let lund = std::fs::canonicalize(shared("lund-exif/01.jpg")).unwrap();
    b.choose_files(&[&lund, &photo]);
    b.wait_for(
        "window.vprState.batch.length === 4 && window.vprState.batch.every(e => e.phase === 'done' || e.phase === 'error')",
        "window.vprState.batch.map(e => e.phase).join(',')",
        Duration::from_secs(180),
    );
    let batch = b.eval("JSON.stringify([...document.querySelectorAll('#batch li')].map(li => [li.dataset.phase, li.textContent]))");
    let batch: Value = serde_json::from_str(batch.as_str().unwrap()).unwrap();
    let phases: Vec<&str> = batch.as_array().unwrap().iter().map(|e| e[0].as_str().unwrap()).collect();
    assert_eq!(phases, ["error", "done", "done", "done"], "{batch}");
    assert!(batch[2][1].as_str().unwrap().contains("01.jpg") && batch[2][1].as_str().unwrap().contains("km off"), "{batch}");
    assert!(batch[3][1].as_str().unwrap().contains(&format!("#1 {TOKYO_DB_ID}")), "{batch}");
    // Choosing the Lund photo in the list shows its answer again, with its GPS error.
    let err = b.eval("document.querySelectorAll('#batch li')[2].click(); document.getElementById('est-error').textContent");
    assert!(err.as_str().unwrap().starts_with("estimate ") && err.as_str().unwrap().contains(" km off"), "{err}");
    assert!(b.eval("!document.getElementById('est-gps').hidden").as_bool().unwrap());

    let shot = b.call("Page.captureScreenshot", json!({ "format": "png" }));
    use base64::Engine as _;
    let png = base64::engine::general_purpose::STANDARD.decode(shot["data"].as_str().unwrap()).unwrap();
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("serve-browser.png");
    std::fs::write(&out, &png).unwrap();
    let img = image::load_from_memory(&png).unwrap();
    assert_eq!((img.width(), img.height()), (1280, 1100));
    eprintln!("screenshot: {}", out.display());
    b.session = None;
    b.call("Browser.close", json!({}));
}

/// A tile server on a free loopback port: every GET gets one 256 x 256 PNG; counts requests.
fn tile_server() -> (std::net::SocketAddr, std::sync::Arc<std::sync::atomic::AtomicUsize>) {
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    let hits = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut png = Vec::new();
    let tile = image::RgbImage::from_fn(256, 256, |x, y| if (x / 32 + y / 32) % 2 == 0 { image::Rgb([226, 232, 240]) } else { image::Rgb([203, 213, 225]) });
    tile.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
    let h = hits.clone();
    std::thread::spawn(move || {
        for stream in listener.incoming().map_while(Result::ok) {
            let (png, h) = (png.clone(), h.clone());
            std::thread::spawn(move || {
                let mut s = stream;
                let mut buf = [0u8; 4096];
                let Ok(n) = s.read(&mut buf) else { return };
                if !buf[..n].starts_with(b"GET /") {
                    return;
                }
                h.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let head = format!("HTTP/1.1 200 OK\r\ncontent-type: image/png\r\ncontent-length: {}\r\nconnection: close\r\n\r\n", png.len());
                let _ = s.write_all(head.as_bytes()).and_then(|_| s.write_all(&png));
            });
        }
    });
    (addr, hits)
}

/// An index of 259,040 entries at the Daejeon520 positions: a 16-D model trained on sf-toy (real
/// weights), one synthetic unit descriptor per entry, `vpr index build --descriptors`.
fn city_index(root: &std::path::Path) -> PathBuf {
    let model = root.join("city.vprm");
    let o = common::vpr()
        .args(["train", "--pipeline", "effnet-lite0/s16/top1000/pca16 | spoc | none", "--out"])
        .arg(&model)
        .arg(shared("sf-toy/database"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", common::text(&o));
    let panos = std::fs::read_to_string(shared("ground-truth-only/daejeon520/database.csv")).unwrap();
    let (mut list, mut csv) = (String::new(), String::from("path,lat,lon,heading\n"));
    let mut n = 0usize;
    for line in panos.lines() {
        let f: Vec<&str> = line.split(',').collect();
        let (Some(id), Some(lat), Some(lon)) = (f.first(), f.get(1), f.get(2)) else { continue };
        if lat.parse::<f64>().is_err() {
            continue;
        }
        for yaw in 0..8 {
            let path = format!("daejeon/{id}_{}.jpg", yaw * 45);
            list.push_str(&path);
            list.push('\n');
            csv.push_str(&format!("{path},{lat},{lon},{}\n", yaw * 45));
            n += 1;
        }
    }
    assert_eq!(n, 259_040, "Daejeon520 has 32,380 panoramas");
    // Unit vectors from a fixed xorshift stream: the map needs positions, not descriptors.
    let d = 16;
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut data = Vec::with_capacity(n * d);
    for _ in 0..n {
        let row: Vec<f32> = (0..d)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
            })
            .collect();
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        data.extend(row.iter().map(|v| v / norm));
    }
    let npy = root.join("city.npy");
    vpr_data::npy::write(&npy, &[n, d], &data).unwrap();
    std::fs::write(npy.with_extension("txt"), list).unwrap();
    std::fs::write(root.join("positions.csv"), csv).unwrap();
    let index = root.join("index");
    let o = common::vpr()
        .args(["index", "build", "--model"])
        .arg(&model)
        .arg("--descriptors")
        .arg(&npy)
        .arg("--positions")
        .arg(root.join("positions.csv"))
        .args(["--commit-every", "100000", "--out"])
        .arg(&index)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", common::text(&o));
    index
}

#[test]
fn the_map_holds_a_city_of_259040_images() {
    let Some(bin) = chromium_or_skip() else { return };
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let t = Instant::now();
    let index = city_index(dir.path());
    eprintln!("city index of 259,040 entries built in {:.1} s", t.elapsed().as_secs_f64());
    let (tiles, tile_hits) = tile_server();
    let tile_url = format!("http://{tiles}/{{z}}/{{x}}/{{y}}.png");
    let srv = common::server::Server::start_with(&index, &["--tiles", &tile_url]);

    // The API: the map summary, and every entry counted once in a box around the city.
    let summary = vpr_server::client::blocking_request(srv.addr, "GET", "/v1/map", &[], Vec::new()).unwrap().json().unwrap();
    assert_eq!(summary["count"], 259_040);
    assert_eq!(summary["with_position"], 259_040);
    assert_eq!(summary["tiles"], tile_url.as_str());
    let b: Vec<f64> = summary["bounds"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let q = format!("/v1/map/points?bbox={},{},{},{}&cell=50", b[0] - 1.0, b[1] - 1.0, b[2] + 1.0, b[3] + 1.0);
    let binned = vpr_server::client::blocking_request(srv.addr, "GET", &q, &[], Vec::new()).unwrap().json().unwrap();
    let counted: f64 = binned["clusters"].as_array().unwrap().chunks(3).map(|c| c[2].as_f64().unwrap()).sum::<f64>()
        + binned["points"].as_array().unwrap().len() as f64 / 2.0;
    assert_eq!(binned["ordinals"].as_array().unwrap().len() * 2, binned["points"].as_array().unwrap().len());
    assert_eq!(counted, 259_040.0, "each entry in exactly one cell");
    let page = vpr_server::client::blocking_request(srv.addr, "GET", "/", &[], Vec::new()).unwrap();
    let csp = page.header("content-security-policy").unwrap_or_default();
    assert!(csp.contains(&format!("img-src 'self' data: blob: http://{tiles};")), "{csp}");

    let mut br = Browser::launch(&bin);
    br.open(srv.addr, 1280, 900);
    assert_eq!(br.eval("document.getElementById('dbinfo').textContent"), "259040 database images, 259040 with GPS");
    let first = br.eval("window.vprState.map.firstDrawMs").as_f64().unwrap();
    let page_first = br.eval("window.vprState.map.pageDrawMs").as_f64().unwrap();
    let drawn = br.eval("window.vprState.map.clusters + window.vprState.map.points").as_f64().unwrap();
    assert!(drawn > 1000.0, "the city is drawn: {drawn} cells");
    // Pans (arrow keys; three screens to the right, so the layer must be refetched) and zooms
    // (each '+' changes the cell size 1.5x), each measured until drawn with fresh cells.
    let step = "(k => { const m = window.vprState.map; m.settled = false; document.getElementById('map').dispatchEvent(new KeyboardEvent('keydown', { key: k, bubbles: true })); })";
    let mut settle = Vec::new();
    let mut act = |br: &mut Browser, key: &str| {
        br.eval(&format!("{step}('{key}')"));
        br.wait_for("window.vprState.map.settled", "window.vprState.map.layers", Duration::from_secs(20));
        let ms = br.eval("window.vprState.map.settleMs[window.vprState.map.settleMs.length - 1]").as_f64().unwrap();
        settle.push((key.to_string(), ms));
    };
    for _ in 0..3 {
        act(&mut br, "+");
    }
    for _ in 0..25 {
        act(&mut br, "ArrowRight");
    }
    for _ in 0..12 {
        act(&mut br, "+");
    }
    for _ in 0..4 {
        act(&mut br, "ArrowDown");
    }
    let layers = br.eval("window.vprState.map.layers").as_f64().unwrap();
    let state = br.eval("JSON.stringify(window.vprState.map)");
    let worst = settle.iter().map(|s| s.1).fold(0.0, f64::max);
    let mut sorted: Vec<f64> = settle.iter().map(|s| s.1).collect();
    sorted.sort_by(f64::total_cmp);
    eprintln!(
        "city map: first draw {first:.0} ms ({page_first:.0} ms after navigation start); {} pans/zooms: median {:.1} ms, worst {worst:.1} ms; {layers} layers fetched; {state}",
        settle.len(),
        sorted[sorted.len() / 2]
    );
    assert!(first < 200.0, "first draw of the city took {first:.0} ms");
    assert!(worst < 200.0, "a pan or zoom took {worst:.0} ms: {settle:?}");
    assert!(layers >= 10.0, "zooms and long pans fetch fresh cells: {layers}");
    // Deep in, at the first panorama: its 8 views on their own, named on hover.
    let first_pano = std::fs::read_to_string(shared("ground-truth-only/daejeon520/database.csv")).unwrap();
    let f: Vec<&str> = first_pano.lines().next().unwrap().split(',').collect();
    let (lat, lon): (f64, f64) = (f[1].parse().unwrap(), f[2].parse().unwrap());
    let p = &summary["plane"];
    let x = (lon - p["lon0"].as_f64().unwrap()) * p["cos0"].as_f64().unwrap() * 111_320.0;
    let y = (lat - p["lat0"].as_f64().unwrap()) * 110_574.0;
    br.eval(&format!("view.cx = {x}; view.cy = {y}; view.scale = 20; draw(); 0"));
    br.wait_for("window.vprState.map.settled", "window.vprState.map.layers", Duration::from_secs(20));
    assert!(br.eval("window.vprState.map.ids && window.vprState.map.points >= 8").as_bool().unwrap(), "{}", br.eval("JSON.stringify(window.vprState.map)"));
    let tip = br.eval(
        "(() => { const r = document.getElementById('map').getBoundingClientRect();
           document.getElementById('map').dispatchEvent(new PointerEvent('pointermove', { clientX: r.left + r.width / 2, clientY: r.top + r.height / 2, bubbles: true }));
           return document.getElementById('map-tip').textContent; })()",
    );
    assert!(tip.as_str().unwrap().contains(&format!("daejeon/{}_0.jpg", f[0])), "{tip}");
    // The tile layer: requested from the configured server only, drawn under the points.
    let loaded = br.eval("window.vprState.map.tiles.loaded").as_f64().unwrap();
    assert!(loaded > 0.0 && tile_hits.load(std::sync::atomic::Ordering::Relaxed) > 0, "{state}");
    // The whole city again, for the eye: target/tmp/serve-city.png.
    br.eval("fit(); draw(); 0");
    br.wait_for("window.vprState.map.settled", "window.vprState.map.layers", Duration::from_secs(20));
    let shot = br.call("Page.captureScreenshot", json!({ "format": "png" }));
    use base64::Engine as _;
    let png = base64::engine::general_purpose::STANDARD.decode(shot["data"].as_str().unwrap()).unwrap();
    std::fs::write(PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("serve-city.png"), &png).unwrap();
    br.session = None;
    br.call("Browser.close", json!({}));
}

/// A service with an API key: the page asks for it, keeps it as a cookie, and then works.
#[test]
fn the_page_asks_for_the_api_key_once() {
    let Some(bin) = chromium_or_skip() else { return };
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let key = "page-test-key-0123456789abc";
    let srv = common::server::Server::start_with(common::server::index(), &["--api-key", key]);
    let mut b = Browser::launch(&bin);
    b.navigate(srv.addr, 1280, 1100);
    b.wait_for("!!(window.vprState && window.vprState.locked)", "document.readyState", Duration::from_secs(30));
    assert_eq!(b.eval("document.getElementById('key-form').hidden"), false, "the key is asked for");
    assert!(b.eval("document.getElementById('dbinfo').textContent").as_str().unwrap().contains("no API key given"));
    b.eval(&format!("document.getElementById('key').value = '{key}'; document.getElementById('key-form').requestSubmit(); 0"));
    std::thread::sleep(Duration::from_millis(300));
    b.wait_for("!!(window.vprState && window.vprState.ready && window.vprState.map.settled)", "document.readyState", Duration::from_secs(30));
    assert_eq!(b.eval("document.getElementById('dbinfo').textContent"), "18 database images, 1 with GPS");
    assert_eq!(b.eval("document.getElementById('key-form').hidden"), true);
    b.session = None;
    b.call("Browser.close", json!({}));
}
