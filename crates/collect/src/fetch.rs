//! Imagery clients: the views near each point of a plan, from Mapillary (API v4) or the Google
//! Street View Static API, into a folder with its `database.csv`.
//!
//! * **Mapillary**: `GET {base}/images?fields=id,computed_geometry,compass_angle,captured_at,
//!   is_pano,thumb_2048_url&bbox=W,S,E,N&limit=L` with the token in an `Authorization: OAuth`
//!   header, a box of `radius` metres around each point; each image's 2048-px thumbnail is
//!   downloaded. Panoramic images go to `panoramas/` with a `panoramas.csv` that `vpr dataset
//!   crop` reads as it is; the others are views.
//! * **Street View**: `GET {base}/maps/api/streetview/metadata?location=LAT,LON&radius=R` gives the
//!   nearest panorama (id, position, date, copyright), then `GET {base}/maps/api/streetview?
//!   pano=ID&size=WxH&heading=H&pitch=P&fov=F` one view per heading.
//!
//! Keys come from the environment (`MAPILLARY_ACCESS_TOKEN`, `GOOGLE_MAPS_API_KEY`) and are never
//! written to disk or printed: every URL in a message has them replaced by `***`. Rate limits
//! (HTTP 429, Street View's `OVER_QUERY_LIMIT`) and server errors are retried with exponential
//! backoff (honouring `Retry-After`); a malformed answer is reported for its point, which stays
//! undone so a rerun tries it again. Progress is a journal (`fetch-journal.jsonl`, one JSON line
//! per downloaded image and per finished point, flushed as it goes): a rerun after an interruption
//! fetches only what is missing, images are written atomically (a partial file is never kept),
//! and images are de-duplicated by Mapillary id / Street View panorama id across points. Each
//! image's licence and attribution are recorded in `database.csv`.

use std::collections::{HashMap, HashSet};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Where the images come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Mapillary,
    StreetView,
}

impl std::str::FromStr for Source {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mapillary" => Ok(Source::Mapillary),
            "streetview" | "street-view" => Ok(Source::StreetView),
            _ => Err(format!("{s:?}: expected mapillary or streetview")),
        }
    }
}

impl Source {
    /// The environment variable holding the credential.
    pub fn key_env(self) -> &'static str {
        match self {
            Source::Mapillary => "MAPILLARY_ACCESS_TOKEN",
            Source::StreetView => "GOOGLE_MAPS_API_KEY",
        }
    }
    /// The service's address (overridable for a proxy or a test server).
    pub fn default_base(self) -> &'static str {
        match self {
            Source::Mapillary => "https://graph.mapillary.com",
            Source::StreetView => "https://maps.googleapis.com",
        }
    }
    pub fn base_env(self) -> &'static str {
        match self {
            Source::Mapillary => "VPR_MAPILLARY_URL",
            Source::StreetView => "VPR_STREETVIEW_URL",
        }
    }
}

/// How to fetch.
#[derive(Debug, Clone)]
pub struct FetchConfig {
    pub source: Source,
    pub base_url: String,
    pub key: String,
    /// Metres around each plan point to look for images.
    pub radius_m: f64,
    /// Mapillary: at most this many images per point.
    pub per_point: usize,
    /// Street View: views per panorama (headings evenly spaced from north), pitch, FOV, size.
    pub yaws: usize,
    pub pitch_deg: f64,
    pub fov_deg: f64,
    pub size: u32,
    /// Tries per request before giving up, and the first backoff.
    pub max_tries: u32,
    pub backoff: Duration,
    pub timeout: Duration,
}

impl FetchConfig {
    pub fn new(source: Source, key: String) -> Self {
        FetchConfig {
            source,
            base_url: source.default_base().to_string(),
            key,
            radius_m: 10.0,
            per_point: 20,
            yaws: 8,
            pitch_deg: 10.0,
            fov_deg: 90.0,
            size: 640,
            max_tries: 6,
            backoff: Duration::from_millis(500),
            timeout: Duration::from_secs(30),
        }
    }
}

/// One point of a plan (`vpr dataset plan`'s `id,lat,lon,...`, or any CSV with lat/lon).
#[derive(Debug, Clone, PartialEq)]
pub struct PlanRow {
    pub id: String,
    pub lat: f64,
    pub lon: f64,
}

/// Reads a plan CSV: an `id` column (else the row number) and `lat`/`lon`.
pub fn read_plan(path: &Path) -> Result<Vec<PlanRow>, String> {
    let mut r = csv::Reader::from_path(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let head: Vec<String> = r.headers().map_err(|e| format!("{}: {e}", path.display()))?.iter().map(|h| h.trim().to_ascii_lowercase()).collect();
    let col = |names: &[&str]| head.iter().position(|h| names.contains(&h.as_str()));
    let (Some(la), Some(lo)) = (col(&["lat", "latitude"]), col(&["lon", "lng", "longitude"])) else {
        return Err(format!("{}: needs lat and lon columns (header {head:?})", path.display()));
    };
    let idc = col(&["id"]);
    let mut out = Vec::new();
    for (i, rec) in r.records().enumerate() {
        let rec = rec.map_err(|e| format!("{}: line {}: {e}", path.display(), i + 2))?;
        let num = |c: usize| rec.get(c).and_then(|v| v.trim().parse::<f64>().ok()).ok_or_else(|| format!("{}: line {}: column {} is not a number", path.display(), i + 2, head[c]));
        let (lat, lon) = (num(la)?, num(lo)?);
        if !(lat.abs() <= 90.0 && lon.abs() <= 180.0) {
            return Err(format!("{}: line {}: {lat},{lon} is not a position", path.display(), i + 2));
        }
        let id = idc.and_then(|c| rec.get(c)).map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).unwrap_or_else(|| i.to_string());
        out.push(PlanRow { id, lat, lon });
    }
    Ok(out)
}

/// A journal line.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "lowercase")]
enum Entry {
    Image(ImageRecord),
    Point { point: String, images: usize },
}

/// One downloaded image, as `database.csv` lists it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ImageRecord {
    /// De-duplication key (`mly:<id>`, `sv:<pano>:<heading>`).
    pub key: String,
    pub path: String,
    pub lat: f64,
    pub lon: f64,
    pub heading: Option<f64>,
    pub pitch: Option<f64>,
    pub panorama: String,
    pub time: Option<String>,
    pub is_pano: bool,
    pub licence: String,
    pub attribution: String,
}

/// What a fetch did.
#[derive(Debug, Default)]
pub struct FetchReport {
    pub points_done: usize,
    /// Points finished by an earlier run.
    pub points_skipped: usize,
    pub images_new: usize,
    /// Images a point found that an earlier point (or run) already had.
    pub duplicates: usize,
    pub retries: usize,
    /// Points that failed (reason; they stay undone for the next run).
    pub failed: Vec<(String, String)>,
    pub images_total: usize,
    pub panoramas_total: usize,
}

/// Replaces credential values in a URL by `***`.
pub fn redact(url: &str, key: &str) -> String {
    if key.is_empty() {
        url.to_string()
    } else {
        url.replace(key, "***")
    }
}

struct Client {
    agent: ureq::Agent,
    cfg: FetchConfig,
    retries: usize,
}

/// Why a request did not produce a body.
enum Failure {
    /// Give up on this point (a malformed answer, a missing image): reported, retried next run.
    Point(String),
    /// Stop the whole fetch (the key is refused).
    Fatal(String),
}

const MAX_BODY: u64 = 64 << 20;

impl Client {
    fn new(cfg: FetchConfig) -> Self {
        let agent = ureq::AgentBuilder::new().timeout(cfg.timeout).user_agent(concat!("vpr/", env!("CARGO_PKG_VERSION"))).build();
        Client { agent, cfg, retries: 0 }
    }

    fn wait(&self, attempt: u32, retry_after: Option<u64>) {
        let base = self.cfg.backoff.saturating_mul(1 << attempt.min(6));
        let d = retry_after.map(Duration::from_secs).unwrap_or(base).min(Duration::from_secs(60));
        std::thread::sleep(d);
    }

    /// GET with retries on 429, 5xx and transport errors.
    fn get(&mut self, url: &str) -> Result<Vec<u8>, Failure> {
        let shown = redact(url, &self.cfg.key);
        let mut last = String::new();
        for attempt in 0..self.cfg.max_tries.max(1) {
            if attempt > 0 {
                self.retries += 1;
            }
            let mut req = self.agent.get(url);
            // The token goes to the API only, never to the CDN hosts its thumbnail URLs name.
            if self.cfg.source == Source::Mapillary && url.starts_with(self.cfg.base_url.as_str()) {
                req = req.set("Authorization", &format!("OAuth {}", self.cfg.key));
            }
            match req.call() {
                Ok(resp) => {
                    let mut body = Vec::new();
                    match resp.into_reader().take(MAX_BODY + 1).read_to_end(&mut body) {
                        Ok(_) if body.len() as u64 > MAX_BODY => return Err(Failure::Point(format!("{shown}: answer over {MAX_BODY} bytes"))),
                        Ok(_) => return Ok(body),
                        Err(e) => {
                            last = format!("reading the answer: {e}");
                            self.wait(attempt, None);
                        }
                    }
                }
                Err(ureq::Error::Status(code, resp)) if code == 429 || code >= 500 => {
                    let ra = resp.header("Retry-After").and_then(|v| v.trim().parse::<u64>().ok());
                    last = format!("HTTP {code}");
                    if attempt + 1 < self.cfg.max_tries {
                        self.wait(attempt, ra);
                    }
                }
                Err(ureq::Error::Status(code, resp)) => {
                    let text = resp.into_string().unwrap_or_default();
                    let snippet: String = redact(&text, &self.cfg.key).chars().take(200).collect();
                    let msg = format!("{shown}: HTTP {code}: {snippet}");
                    return Err(if code == 401 || code == 403 { Failure::Fatal(format!("{msg} (is {} right?)", self.cfg.source.key_env())) } else { Failure::Point(msg) });
                }
                Err(ureq::Error::Transport(t)) => {
                    last = redact(&t.to_string(), &self.cfg.key);
                    if attempt + 1 < self.cfg.max_tries {
                        self.wait(attempt, None);
                    }
                }
            }
        }
        Err(Failure::Point(format!("{shown}: gave up after {} tries (last: {last})", self.cfg.max_tries)))
    }

    fn json(&mut self, url: &str) -> Result<Value, Failure> {
        let body = self.get(url)?;
        serde_json::from_slice(&body).map_err(|e| Failure::Point(format!("{}: malformed answer (not JSON: {e})", redact(url, &self.cfg.key))))
    }
}

fn is_jpeg(b: &[u8]) -> bool {
    b.starts_with(&[0xff, 0xd8, 0xff])
}

struct Journal {
    file: std::fs::File,
}

impl Journal {
    /// Opens (creating) the journal and returns what it already holds. A torn last line (the
    /// process died mid-write) is ignored; any other bad line is an error.
    fn open(path: &Path) -> Result<(Journal, Vec<Entry>), String> {
        let mut entries = Vec::new();
        if let Ok(text) = std::fs::read_to_string(path) {
            let lines: Vec<&str> = text.lines().collect();
            for (i, l) in lines.iter().enumerate() {
                if l.trim().is_empty() {
                    continue;
                }
                match serde_json::from_str::<Entry>(l) {
                    Ok(e) => entries.push(e),
                    Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => {}
                    Err(e) => return Err(format!("{}: line {}: {e}", path.display(), i + 1)),
                }
            }
            if !text.is_empty() && !text.ends_with('\n') {
                // Drop the torn tail so appends start on a fresh line.
                let keep = text.rfind('\n').map_or(0, |i| i + 1);
                std::fs::write(path, &text[..keep]).map_err(|e| format!("{}: {e}", path.display()))?;
            }
        }
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Ok((Journal { file }, entries))
    }

    fn append(&mut self, e: &Entry) -> Result<(), String> {
        let mut line = serde_json::to_string(e).map_err(|e| e.to_string())?;
        line.push('\n');
        self.file.write_all(line.as_bytes()).and_then(|_| self.file.sync_data()).map_err(|e| format!("writing the fetch journal: {e}"))
    }
}

/// What a fetch has: the images on disk (from the journal and this run), appended to the journal
/// as each arrives.
struct Store {
    out: PathBuf,
    have: HashSet<String>,
    images: Vec<ImageRecord>,
    journal: Journal,
    new: usize,
    duplicates: usize,
}

impl Store {
    fn has(&self, key: &str) -> bool {
        self.have.contains(key)
    }

    /// Records a downloaded image (journal first, so a crash after this line keeps it).
    fn add(&mut self, rec: ImageRecord) -> Result<(), Failure> {
        self.journal.append(&Entry::Image(rec.clone())).map_err(Failure::Fatal)?;
        self.have.insert(rec.key.clone());
        self.images.push(rec);
        self.new += 1;
        Ok(())
    }
}

/// File-name-safe form of a service id.
fn safe(id: &str) -> String {
    id.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

/// Fetches the images near every plan point into `out` (see the module notes) and writes
/// `out/database.csv` (and `out/panoramas.csv` for panoramic Mapillary images).
pub fn fetch(plan: &[PlanRow], cfg: FetchConfig, out: &Path, mut progress: impl FnMut(usize, usize)) -> Result<FetchReport, String> {
    if cfg.key.trim().is_empty() {
        return Err(format!("no credential: set {}", cfg.source.key_env()));
    }
    for d in ["images", "panoramas"] {
        std::fs::create_dir_all(out.join(d)).map_err(|e| format!("{}: {e}", out.join(d).display()))?;
    }
    let (journal, old) = Journal::open(&out.join("fetch-journal.jsonl"))?;
    let mut done_points: HashSet<String> = HashSet::new();
    let mut store = Store { out: out.to_path_buf(), have: HashSet::new(), images: Vec::new(), journal, new: 0, duplicates: 0 };
    for e in old {
        match e {
            Entry::Point { point, .. } => {
                done_points.insert(point);
            }
            Entry::Image(r) => {
                // Trust the journal only for files still on disk.
                if out.join(&r.path).exists() && store.have.insert(r.key.clone()) {
                    store.images.push(r);
                }
            }
        }
    }
    let mut client = Client::new(cfg.clone());
    let mut rep = FetchReport::default();
    for (k, p) in plan.iter().enumerate() {
        if done_points.contains(&p.id) {
            rep.points_skipped += 1;
            progress(k + 1, plan.len());
            continue;
        }
        let r = match cfg.source {
            Source::Mapillary => mapillary_point(&mut client, p, &mut store),
            Source::StreetView => streetview_point(&mut client, p, &mut store),
        };
        match r {
            Ok(n) => {
                store.journal.append(&Entry::Point { point: p.id.clone(), images: n })?;
                rep.points_done += 1;
            }
            Err(Failure::Point(why)) => rep.failed.push((p.id.clone(), why)),
            Err(Failure::Fatal(why)) => return Err(why),
        }
        progress(k + 1, plan.len());
    }
    rep.retries = client.retries;
    rep.images_new = store.new;
    rep.duplicates = store.duplicates;
    write_manifests(out, &store.images)?;
    rep.images_total = store.images.iter().filter(|r| !r.is_pano).count();
    rep.panoramas_total = store.images.iter().filter(|r| r.is_pano).count();
    Ok(rep)
}

fn save(client: &mut Client, url: &str, dst: &Path) -> Result<(), Failure> {
    let body = client.get(url)?;
    if !is_jpeg(&body) {
        return Err(Failure::Point(format!("{}: the answer is not a JPEG image ({} bytes)", redact(url, &client.cfg.key), body.len())));
    }
    vpr_data::write_atomic(dst, &body).map_err(|e| Failure::Fatal(format!("{}: cannot write: {e}", dst.display())))
}

fn mapillary_point(client: &mut Client, p: &PlanRow, store: &mut Store) -> Result<usize, Failure> {
    let dlat = client.cfg.radius_m / 111_320.0;
    let dlon = client.cfg.radius_m / (111_320.0 * p.lat.to_radians().cos().max(1e-6));
    let url = format!(
        "{}/images?fields=id,computed_geometry,geometry,compass_angle,captured_at,is_pano,thumb_2048_url&bbox={:.7},{:.7},{:.7},{:.7}&limit={}",
        client.cfg.base_url.trim_end_matches('/'),
        p.lon - dlon,
        p.lat - dlat,
        p.lon + dlon,
        p.lat + dlat,
        client.cfg.per_point
    );
    let v = client.json(&url)?;
    let key_text = client.cfg.key.clone();
    let malformed = |why: &str| Failure::Point(format!("{}: malformed answer: {why}", redact(&url, &key_text)));
    let data = v.get("data").and_then(Value::as_array).ok_or_else(|| malformed("no `data` array"))?;
    let mut n = 0;
    for item in data {
        let id = match item.get("id") {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Number(x)) => x.to_string(),
            _ => return Err(malformed("an image without an id")),
        };
        let key = format!("mly:{id}");
        if store.has(&key) {
            store.duplicates += 1;
            continue;
        }
        let geom = item.get("computed_geometry").filter(|g| !g.is_null()).or_else(|| item.get("geometry"));
        let coords = geom.and_then(|g| g.get("coordinates")).and_then(Value::as_array).ok_or_else(|| malformed("an image without geometry"))?;
        let (lon, lat) = match (coords.first().and_then(Value::as_f64), coords.get(1).and_then(Value::as_f64)) {
            (Some(lo), Some(la)) if la.abs() <= 90.0 && lo.abs() <= 180.0 => (lo, la),
            _ => return Err(malformed("coordinates are not [lon, lat]")),
        };
        let Some(thumb) = item.get("thumb_2048_url").and_then(Value::as_str) else {
            return Err(malformed("an image without thumb_2048_url"));
        };
        let is_pano = item.get("is_pano").and_then(Value::as_bool).unwrap_or(false);
        let heading = item.get("compass_angle").and_then(Value::as_f64).map(|h| h.rem_euclid(360.0));
        let time = item.get("captured_at").map(|t| match t {
            Value::String(s) => s.clone(),
            other => other.to_string(),
        });
        let rel = format!("{}/mly_{}.jpg", if is_pano { "panoramas" } else { "images" }, safe(&id));
        save(client, thumb, &store.out.join(&rel))?;
        let rec = ImageRecord {
            key: key.clone(),
            path: rel,
            lat,
            lon,
            heading,
            pitch: None,
            panorama: format!("mly_{}", safe(&id)),
            time,
            is_pano,
            licence: "CC BY-SA 4.0".into(),
            attribution: format!("Mapillary contributors, image {id} (https://www.mapillary.com/app/?pKey={id})"),
        };
        store.add(rec)?;
        n += 1;
    }
    Ok(n)
}

fn streetview_point(client: &mut Client, p: &PlanRow, store: &mut Store) -> Result<usize, Failure> {
    let base = client.cfg.base_url.trim_end_matches('/').to_string();
    let key = client.cfg.key.clone();
    let url = format!("{base}/maps/api/streetview/metadata?location={:.7},{:.7}&radius={:.0}&source=outdoor&key={key}", p.lat, p.lon, client.cfg.radius_m.max(1.0));
    // Street View reports quota and key problems in the body with HTTP 200.
    let mut v = client.json(&url)?;
    let mut tries = 1;
    while v.get("status").and_then(Value::as_str) == Some("OVER_QUERY_LIMIT") && tries < client.cfg.max_tries {
        client.retries += 1;
        client.wait(tries, None);
        v = client.json(&url)?;
        tries += 1;
    }
    let malformed = |why: &str| Failure::Point(format!("{}: malformed answer: {why}", redact(&url, &key)));
    match v.get("status").and_then(Value::as_str) {
        Some("OK") => {}
        Some("ZERO_RESULTS") | Some("NOT_FOUND") => return Ok(0),
        Some("REQUEST_DENIED") => return Err(Failure::Fatal(format!("Street View refused the key (REQUEST_DENIED): check {}", Source::StreetView.key_env()))),
        Some(s) => return Err(Failure::Point(format!("{}: status {s}", redact(&url, &key)))),
        None => return Err(malformed("no status")),
    }
    let pano = v.get("pano_id").and_then(Value::as_str).ok_or_else(|| malformed("no pano_id"))?.to_string();
    let loc = v.get("location").ok_or_else(|| malformed("no location"))?;
    let (lat, lon) = match (loc.get("lat").and_then(Value::as_f64), loc.get("lng").and_then(Value::as_f64)) {
        (Some(la), Some(lo)) if la.abs() <= 90.0 && lo.abs() <= 180.0 => (la, lo),
        _ => return Err(malformed("location is not {lat, lng}")),
    };
    let date = v.get("date").and_then(Value::as_str).map(str::to_string);
    let copyright = v.get("copyright").and_then(Value::as_str).unwrap_or("Google").to_string();
    let mut n = 0;
    let yaws = client.cfg.yaws.max(1);
    let headings: Vec<f64> = (0..yaws).map(|k| 360.0 * k as f64 / yaws as f64).collect();
    if headings.iter().all(|h| store.has(&format!("sv:{pano}:{h:.1}"))) {
        // An earlier point (or run) found the same panorama.
        store.duplicates += 1;
        return Ok(0);
    }
    for &heading in &headings {
        let ikey = format!("sv:{pano}:{heading:.1}");
        if store.has(&ikey) {
            continue;
        }
        let (c, s) = (&client.cfg, client.cfg.size);
        let img = format!(
            "{base}/maps/api/streetview?pano={pano}&size={s}x{s}&heading={heading:.1}&pitch={:.1}&fov={:.1}&return_error_code=true&key={key}",
            c.pitch_deg, c.fov_deg
        );
        let rel = format!("images/sv_{}_h{:03}.jpg", safe(&pano), heading.round() as i64);
        save(client, &img, &store.out.join(&rel))?;
        let rec = ImageRecord {
            key: ikey.clone(),
            path: rel,
            lat,
            lon,
            heading: Some(heading),
            pitch: Some(client.cfg.pitch_deg),
            panorama: pano.clone(),
            time: date.clone(),
            is_pano: false,
            licence: "Google Maps Platform Terms of Service".into(),
            attribution: copyright.clone(),
        };
        store.add(rec)?;
        n += 1;
    }
    Ok(n)
}

fn write_manifests(out: &Path, images: &[ImageRecord]) -> Result<(), String> {
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.2}")).unwrap_or_default();
    let mut by_kind: HashMap<bool, Vec<&ImageRecord>> = HashMap::new();
    for r in images {
        by_kind.entry(r.is_pano).or_default().push(r);
    }
    for (pano, name) in [(false, "database.csv"), (true, "panoramas.csv")] {
        let rows = by_kind.remove(&pano).unwrap_or_default();
        if pano && rows.is_empty() {
            continue;
        }
        let mut w = csv::Writer::from_writer(Vec::new());
        let err = |e: csv::Error| e.to_string();
        w.write_record(["path", "lat", "lon", "heading", "pitch", "panorama", "time", "licence", "attribution"]).map_err(err)?;
        for r in rows {
            w.write_record([
                r.path.clone(),
                format!("{:.7}", r.lat),
                format!("{:.7}", r.lon),
                opt(r.heading),
                opt(r.pitch),
                r.panorama.clone(),
                r.time.clone().unwrap_or_default(),
                r.licence.clone(),
                r.attribution.clone(),
            ])
            .map_err(err)?;
        }
        let bytes = w.into_inner().map_err(|e| e.to_string())?;
        let p: PathBuf = out.join(name);
        vpr_data::write_atomic(&p, &bytes).map_err(|e| format!("{}: cannot write: {e}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_redacted_from_urls() {
        assert_eq!(redact("https://x/y?key=SECRET&a=1", "SECRET"), "https://x/y?key=***&a=1");
    }

    #[test]
    fn a_torn_journal_line_is_dropped_and_appends_continue() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join("j.jsonl");
        std::fs::write(&p, "{\"kind\":\"point\",\"point\":\"1\",\"images\":0}\n{\"kind\":\"poi").unwrap();
        let (mut j, e) = Journal::open(&p).unwrap();
        assert_eq!(e, vec![Entry::Point { point: "1".into(), images: 0 }]);
        j.append(&Entry::Point { point: "2".into(), images: 3 }).unwrap();
        drop(j);
        let (_, e) = Journal::open(&p).unwrap();
        assert_eq!(e.len(), 2);
    }

    #[test]
    fn plans_are_read_with_their_ids() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join("plan.csv");
        std::fs::write(&p, "id,lat,lon,easting\na,36.1,127.2,1\nb,36.2,127.3,2\n").unwrap();
        let rows = read_plan(&p).unwrap();
        assert_eq!(rows[1], PlanRow { id: "b".into(), lat: 36.2, lon: 127.3 });
        std::fs::write(&p, "id,lat\na,1\n").unwrap();
        assert!(read_plan(&p).unwrap_err().contains("lat and lon"));
    }
}
