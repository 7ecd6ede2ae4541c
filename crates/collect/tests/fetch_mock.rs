//! The imagery clients against a local server that follows the services' documented formats:
//! a full fetch, an interrupted fetch resumed without refetching, a 429 storm, a malformed answer
//! and a refused key. No test reaches the real services (nothing here can).

mod mock;

use std::time::Duration;
use vpr_collect::fetch::{fetch, FetchConfig, PlanRow, Source};

fn plan(n: usize) -> Vec<PlanRow> {
    // Points 0.0001 deg (~9 m) apart along a street in Lund.
    (0..n).map(|i| PlanRow { id: format!("p{i}"), lat: 55.6981 + 0.0001 * i as f64, lon: 13.1953 + 0.0001 * i as f64 }).collect()
}

fn cfg(source: Source, m: &mock::Mock) -> FetchConfig {
    let mut c = FetchConfig::new(source, mock::KEY.into());
    c.base_url = m.base.clone();
    c.backoff = Duration::from_millis(1);
    c.yaws = 4;
    c
}

fn csv_rows(p: &std::path::Path) -> Vec<String> {
    std::fs::read_to_string(p).unwrap().lines().skip(1).map(String::from).collect()
}

#[test]
fn mapillary_full_fetch_then_an_interrupted_one_resumes_without_refetching() {
    let m = mock::start();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("mly");
    // First run: an image only the last point lists (its cell's second) is missing on the
    // server, so that point stays undone.
    let pts = plan(6);
    m.state.lock().unwrap().broken_thumbs.insert((1_000_000 + mock::mapillary_cell(pts[5].lon) + 1).to_string());
    let r = fetch(&plan(6), cfg(Source::Mapillary, &m), &out, |_, _| {}).unwrap();
    assert_eq!(r.failed.len(), 1, "{:?}", r.failed);
    assert!(r.failed[0].1.contains("HTTP 404"), "{:?}", r.failed);
    assert_eq!(r.points_done, 5);
    assert!(r.duplicates >= 3, "neighbouring points share images: {r:?}");
    let thumbs_first = m.state.lock().unwrap().by_path.iter().filter(|(p, _)| p.starts_with("/thumb/")).map(|(_, n)| n).sum::<usize>();
    // Interrupted and restarted: the image is back; only the failed point's missing image is fetched.
    m.state.lock().unwrap().broken_thumbs.clear();
    m.state.lock().unwrap().by_path.clear();
    let r2 = fetch(&plan(6), cfg(Source::Mapillary, &m), &out, |_, _| {}).unwrap();
    assert_eq!((r2.points_done, r2.points_skipped), (1, 5), "{r2:?}");
    let s = m.state.lock().unwrap();
    let thumbs_second: usize = s.by_path.iter().filter(|(p, _)| p.starts_with("/thumb/")).map(|(_, n)| n).sum();
    assert_eq!(s.by_path.get("/images"), Some(&1), "only the undone point is asked again");
    assert!(thumbs_second <= 1, "{thumbs_second} thumbnails refetched (first run fetched {thumbs_first})");
    drop(s);
    // Every image once: views in database.csv, panoramas in panoramas.csv, files on disk, no partials.
    let views = csv_rows(&out.join("database.csv"));
    let panos = csv_rows(&out.join("panoramas.csv"));
    assert_eq!(views.len() + panos.len(), r2.images_total + r2.panoramas_total);
    assert!(!panos.is_empty() && !views.is_empty());
    let mut paths: Vec<&str> = views.iter().chain(&panos).map(|l| l.split(',').next().unwrap()).collect();
    let n = paths.len();
    paths.sort();
    paths.dedup();
    assert_eq!(paths.len(), n, "an image listed twice");
    for p in &paths {
        assert!(out.join(p).exists(), "{p}");
    }
    assert!(views[0].contains("CC BY-SA 4.0") && views[0].contains("Mapillary contributors"), "{}", views[0]);
    for e in std::fs::read_dir(out.join("images")).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        assert!(name.ends_with(".jpg") && !name.contains(".tmp"), "left behind: {name}");
    }
    // The key never reaches the disk.
    for f in ["database.csv", "panoramas.csv", "fetch-journal.jsonl"] {
        assert!(!std::fs::read_to_string(out.join(f)).unwrap().contains(mock::KEY), "{f} holds the key");
    }
    // The views read as a dataset.
    let items = vpr_dataset::import::position_csv::read_items(&out.join("database.csv")).unwrap();
    assert_eq!(items.len(), views.len());
    assert!(items.iter().all(|i| i.position.is_some() && i.heading_deg.is_some()));
}

#[test]
fn a_429_storm_is_ridden_out_and_a_malformed_answer_is_reported() {
    let m = mock::start();
    let t = tempfile::tempdir().unwrap();
    {
        let mut s = m.state.lock().unwrap();
        s.storm = 4;
        // The storm takes the first 4 requests; the second point's answer is cut short.
        s.malformed_request = Some(1);
    }
    let r = fetch(&plan(3), cfg(Source::Mapillary, &m), &t.path().join("o"), |_, _| {}).unwrap();
    assert!(r.retries >= 4, "{r:?}");
    assert_eq!(r.failed.len(), 1, "{r:?}");
    assert!(r.failed[0].1.contains("malformed answer"), "{:?}", r.failed);
    assert!(!r.failed[0].1.contains(mock::KEY));
    // A storm longer than the retries is a failure of that point, named, not a hang or a crash.
    m.state.lock().unwrap().storm = 1000;
    let mut c = cfg(Source::Mapillary, &m);
    c.max_tries = 3;
    let r = fetch(&plan(3), c, &t.path().join("o"), |_, _| {}).unwrap();
    assert!(r.failed.iter().all(|(_, why)| why.contains("gave up after 3 tries (last: HTTP 429)")), "{:?}", r.failed);
}

#[test]
fn streetview_fetches_views_per_panorama_once_and_skips_places_without_one() {
    let m = mock::start();
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("sv");
    let pts = plan(6);
    {
        let mut s = m.state.lock().unwrap();
        s.over_limit_once = true;
        s.no_pano.insert(format!("{:.4},{:.4}", pts[5].lat, pts[5].lon));
    }
    let r = fetch(&pts, cfg(Source::StreetView, &m), &out, |_, _| {}).unwrap();
    assert!(r.failed.is_empty(), "{:?}", r.failed);
    assert_eq!(r.points_done, 6);
    // Points ~9 m apart, panoramas every ~22 m: some points share a panorama.
    assert!(r.duplicates >= 1, "{r:?}");
    let rows = csv_rows(&out.join("database.csv"));
    assert_eq!(rows.len() % 4, 0);
    assert_eq!(rows.len(), r.images_total);
    assert!(rows[1].contains(",90.00,10.00,PANO"), "{}", rows[1]);
    assert!(rows[0].contains("© Google"), "{}", rows[0]);
    let s = m.state.lock().unwrap();
    assert_eq!(s.by_path.get("/maps/api/streetview"), Some(&rows.len()), "one request per view, none twice");
    assert!(s.bad_auth == 0);
    drop(s);
    // A refused key stops the fetch with the variable to check, and never prints the key.
    let mut c = cfg(Source::StreetView, &m);
    c.key = "wrong-key".into();
    let e = fetch(&plan(8)[6..], c, &t.path().join("sv2"), |_, _| {}).unwrap_err();
    assert!(e.contains("GOOGLE_MAPS_API_KEY") && !e.contains("wrong-key"), "{e}");
}
