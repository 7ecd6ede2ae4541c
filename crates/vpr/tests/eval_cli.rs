//! `vpr eval` end to end on real images (Gardens Point mini, read in place) in a hand-made
//! manifest with every kind of bad input: a missing database file, a database image without a
//! position, a corrupt query, a query without a position and a query with no positive at any D.

mod common;

use common::{run as vpr, shared, text};

use std::path::Path;

/// Place i of the walk: 0.0003 degrees of latitude (about 33 m) apart.
fn at(i: f64) -> serde_json::Value {
    serde_json::json!({ "lat_lon": { "lat": -27.4770 + 0.0003 * i, "lon": 153.0280 } })
}

/// The manifest: images referenced by absolute path (nothing is copied), paths of the bad
/// inputs inside `dir`.
fn manifest(dir: &Path) -> serde_json::Value {
    let real = |rel: &str| shared(&format!("gardens-point-mini/{rel}")).to_string_lossy().into_owned();
    let item = |path: String, pos: Option<serde_json::Value>| match pos {
        Some(p) => serde_json::json!({ "path": path, "position": p }),
        None => serde_json::json!({ "path": path }),
    };
    let mut db: Vec<serde_json::Value> = (0..6).map(|i| item(real(&format!("ref/{i}.jpg")), Some(at(i as f64)))).collect();
    db.push(item("missing.jpg".into(), Some(at(6.0))));
    db.push(item(real("ref/6.jpg"), None));
    let mut q: Vec<serde_json::Value> = (0..6).map(|i| item(real(&format!("query/{i}.jpg")), Some(at(i as f64)))).collect();
    q.push(item(dir.join("corrupt.jpg").to_string_lossy().into_owned(), Some(at(2.0))));
    q.push(item(real("query/6.jpg"), None));
    // About 3 km away from every database image: no positive at any D.
    q.push(item(real("query/7.jpg"), Some(at(100.0))));
    serde_json::json!({ "name": "gardens-bad-inputs", "db": db, "queries": q })
}

#[test]
fn eval_reports_bad_inputs_writes_the_report_and_reuses_the_cache() {
    let d = tempfile::tempdir().unwrap();
    let ds = d.path().join("set");
    std::fs::create_dir_all(&ds).unwrap();
    let jpg = std::fs::read(shared("gardens-point-mini/query/8.jpg")).unwrap();
    std::fs::write(ds.join("corrupt.jpg"), &jpg[..jpg.len() / 3]).unwrap();
    std::fs::write(ds.join("manifest.json"), serde_json::to_vec(&manifest(&ds)).unwrap()).unwrap();
    let out = d.path().join("reports/run1");
    let args = |out: &Path, pipelines: &str| -> Vec<String> {
        [
            "eval", "--dataset", ds.to_str().unwrap(), "--out", out.to_str().unwrap(), "--pipelines", pipelines,
            "--thresholds", "10,25,50", "--kmeans-iters", "5", "--grid-queries", "4",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let a = args(&out, "gem,vlad(k=16)");
    let o = vpr(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    assert!(log.contains("excluded database image missing.jpg (missing)"), "{log}");
    assert!(log.contains("corrupt.jpg (unreadable"), "{log}");
    assert!(log.contains("(no_position)"), "{log}");
    assert!(log.contains("1 without positives"), "{log}");

    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let input = &r["input"];
    assert_eq!((input["db_listed"].as_u64(), input["db_used"].as_u64()), (Some(8), Some(6)));
    assert_eq!((input["queries_listed"].as_u64(), input["queries_used"].as_u64()), (Some(9), Some(7)));
    assert_eq!(input["excluded_db_counts"], serde_json::json!({ "missing": 1, "no_position": 1 }));
    assert_eq!(input["excluded_query_counts"], serde_json::json!({ "unreadable": 1, "no_position": 1 }));
    assert!(r["counting"].as_array().unwrap().len() >= 3);
    assert!(r["precision_definition"].as_str().unwrap().contains("/ N"));
    let methods = r["methods"].as_array().unwrap();
    assert_eq!(methods.len(), 2, "{}", r["failed_methods"]);
    for m in methods {
        let main = &m["scores"]["main"];
        // Main D = 25 m: 6 queries have their own place as positive; the far one has none.
        assert_eq!(main["threshold"].as_f64(), Some(25.0));
        assert_eq!((main["evaluated"].as_u64(), main["without_positives"].as_u64()), (Some(6), Some(1)));
        assert_eq!(main["recall"].as_array().unwrap().len(), 50, "curve to N = 50");
        for e in m["scores"]["sweep"].as_array().unwrap() {
            assert_eq!(e["without_positives"].as_u64(), Some(1), "no positive at any D");
        }
        // Geographic set: the position estimate is reported beside top-1.
        let p = &m["scores"]["position"];
        assert_eq!(p["top1"]["count"].as_u64(), Some(7));
        assert!(p["estimate"]["count"].as_u64().unwrap() >= 6);
        let dir = out.join(m["dir"].as_str().unwrap());
        let csv = std::fs::read_to_string(dir.join("predictions.csv")).unwrap();
        assert!(csv.starts_with("query,rank,db_image,score,distance,correct\n"));
        assert_eq!(csv.lines().count(), 1 + 7 * 6);
        let (shape, ids) = vpr_data::npy::read::<i64>(&dir.join("ranking.npy")).unwrap();
        assert_eq!(shape, vec![7, 6]);
        assert!(ids.iter().all(|&i| (0..6).contains(&i)));
        let (dshape, _) = vpr_data::npy::read::<f32>(&dir.join("query_descriptors.npy")).unwrap();
        assert_eq!(dshape[0], 7);
    }
    for f in ["report.md", "report.csv"] {
        assert!(std::fs::metadata(out.join(f)).unwrap().len() > 100, "{f}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("Excluded inputs") && md.contains("missing.jpg") && md.contains("Precision@N = mean"));
    let figs = r["figures"].as_array().unwrap();
    for stem in ["recall_at_n_effnet-lite0", "precision_at_n_effnet-lite0", "recall_vs_d_effnet-lite0", "map_effnet-lite0__gem", "grid_effnet-lite0__gem"] {
        let png = out.join(format!("figures/{stem}.png"));
        let img = image::open(&png).unwrap_or_else(|e| panic!("{}: {e}", png.display()));
        assert!(img.width() > 300 && img.height() > 200);
        let svg = std::fs::read_to_string(out.join(format!("figures/{stem}.svg"))).unwrap();
        assert!(svg.starts_with("<svg") && svg.len() > 500, "{stem}");
        assert!(figs.iter().any(|f| f.as_str() == Some(&format!("figures/{stem}.png"))));
    }

    // Other pooling settings on the same images: every feature comes from the cache (the
    // corrupt image's failure too), so the network is never loaded.
    let out2 = d.path().join("reports/run2");
    let a = args(&out2, "spoc,mac");
    let o = vpr(&a.iter().map(String::as_str).collect::<Vec<_>>());
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    assert!(log.contains("0 extracted") && log.contains("(network not loaded)"), "{log}");
    let r2: serde_json::Value = serde_json::from_slice(&std::fs::read(out2.join("report.json")).unwrap()).unwrap();
    for x in r2["extraction"].as_array().unwrap() {
        assert_eq!(x["extracted"].as_u64(), Some(0));
        assert_eq!(x["backbone_loaded"].as_bool(), Some(false));
    }
    assert_eq!(r2["input"]["excluded_query_counts"]["unreadable"].as_u64(), Some(1));
    assert_eq!(r2["methods"].as_array().unwrap().len(), 2);
}

#[test]
fn eval_refuses_bad_arguments_with_clear_errors() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("r");
    let o = vpr(&["eval", "--dataset", "/nonexistent/set", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(text(&o).contains("/nonexistent/set"), "{}", text(&o));
    let g = shared("gardens-point-mini");
    let o = vpr(&["eval", "--dataset", g.to_str().unwrap(), "--out", out.to_str().unwrap(), "--pipelines", "nonsense"]);
    assert!(!o.status.success());
    assert!(text(&o).contains("nonsense"), "{}", text(&o));
    assert!(!text(&o).contains("panicked"));
}

/// A single-capture set (only `database.csv`: path, lat, lon, heading, panorama, same_as) is
/// evaluated leave-one-out, and a pipeline that finished before a later one failed is kept: its
/// folder and report entry are on disk, and a rerun reloads it instead of training again.
#[test]
fn leave_one_out_and_finished_pipelines_survive_a_later_failure() {
    let d = tempfile::tempdir().unwrap();
    let ds = d.path().join("loo");
    std::fs::create_dir_all(&ds).unwrap();
    // Gardens Point: ref/i and query/i show place i (two walks); places are 33 m apart. Each
    // image is its own panorama, except that query/3 is declared the same capture as ref/3.
    let mut csv = String::from("path,lat,lon,heading,panorama,same_as\n");
    for i in 0..10 {
        let lat = -27.4770 + 0.0003 * i as f64;
        let r = shared(&format!("gardens-point-mini/ref/{i}.jpg"));
        let q = shared(&format!("gardens-point-mini/query/{i}.jpg"));
        csv.push_str(&format!("{},{lat},153.028,0,r{i},\n", r.display()));
        csv.push_str(&format!("{},{lat},153.028,0,q{i},{}\n", q.display(), if i == 3 { "r3" } else { "" }));
    }
    std::fs::write(ds.join("database.csv"), csv).unwrap();
    let out = d.path().join("report");
    let run = || {
        vpr(&[
            "eval", "--dataset", ds.to_str().unwrap(), "--out", out.to_str().unwrap(), "--pipelines", "gem,vlad(k=100000)",
            "--thresholds", "10,25", "--kmeans-iters", "3", "--grid-queries", "2",
        ])
    };
    let o = run();
    let log = text(&o);
    assert!(o.status.success(), "the finished method makes the run a success: {log}");
    assert!(log.contains("leave-one-out"), "{log}");
    assert!(log.contains("vlad(k=100000): failed") && log.contains("too few for a 100000-word codebook"), "{log}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(r["methods"].as_array().unwrap().len(), 1);
    assert_eq!(r["failed_methods"].as_array().unwrap().len(), 1);
    let m = &r["methods"][0];
    let main = &m["scores"]["main"];
    // 20 queries; 19 have their other-walk twin within 25 m; q3's twin r3 is the same capture
    // (excluded) and so is r3's twin: both have no positive.
    assert_eq!((main["evaluated"].as_u64(), main["without_positives"].as_u64()), (Some(18), Some(2)), "{main}");
    let dir = out.join(m["dir"].as_str().unwrap());
    assert!(dir.join("method.json").exists());
    let db: Vec<String> = std::fs::read_to_string(out.join("db.txt")).unwrap().lines().map(str::to_string).collect();
    assert_eq!(db.len(), 20);
    let (shape, ids) = vpr_data::npy::read::<i64>(&dir.join("ranking.npy")).unwrap();
    assert_eq!(shape[0], 20);
    let n = shape[1];
    assert_eq!(n, 19, "20 images minus itself (and, for q3 and r3, minus the same_as twin)");
    for q in 0..20 {
        let row = &ids[q * n..(q + 1) * n];
        assert!(!row.contains(&(q as i64)), "query {q} was matched with itself");
        let twin_same = |a: usize, b: usize| db[a].contains("query/3.jpg") && db[b].contains("ref/3.jpg") || db[b].contains("query/3.jpg") && db[a].contains("ref/3.jpg");
        for &j in row.iter().filter(|&&j| j >= 0) {
            assert!(!twin_same(q, j as usize), "query {q} matched with its same_as panorama {j}");
        }
    }
    assert!(!dir.join("query_descriptors.npy").exists(), "leave-one-out queries are the database rows");

    // The rerun keeps the finished pipeline and tries the failed one again.
    let before = std::fs::read(dir.join("ranking.npy")).unwrap();
    let o = run();
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    assert!(log.contains("gem: finished in an earlier run") && log.contains("reloaded"), "{log}");
    assert!(log.contains("vlad(k=100000): failed"), "{log}");
    assert_eq!(std::fs::read(dir.join("ranking.npy")).unwrap(), before);
    let r2: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(r2["methods"][0]["scores"]["main"], r["methods"][0]["scores"]["main"]);
}

/// `--rerank`: every pipeline also appears re-ranked by geometric verification of its top K
/// (XFeat keypoints), beside its first stage; the re-ranked list holds the same images in its
/// first K places, only re-ordered, and a rerun reloads both.
#[test]
fn rerank_rows_beside_the_first_stage() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("r");
    let g = shared("gardens-point-mini");
    let run = || {
        vpr(&[
            "eval", "--dataset", g.to_str().unwrap(), "--out", out.to_str().unwrap(), "--pipelines", "spoc",
            "--rerank", "rerank(xfeat;k=6;n=512;min=8)", "--grid-queries", "2",
        ])
    };
    let o = run();
    let log = text(&o);
    assert!(o.status.success(), "{log}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    let m = r["methods"].as_array().unwrap();
    assert_eq!(m.len(), 2, "{}", r["failed_methods"]);
    assert_eq!(m[1]["label"].as_str(), Some("spoc + rerank(xfeat;k=6;n=512;min=8)"));
    assert!(m[1]["notes"][0].as_str().unwrap().contains("ms per query"), "{}", m[1]["notes"]);
    let ids = |dir: &str| vpr_data::npy::read::<i64>(&out.join(dir).join("ranking.npy")).unwrap();
    let (s1, a) = ids(m[0]["dir"].as_str().unwrap());
    let (s2, b) = ids(m[1]["dir"].as_str().unwrap());
    assert_eq!(s1, s2);
    let n = s1[1];
    for q in 0..s1[0] {
        let mut x: Vec<i64> = a[q * n..q * n + 6].to_vec();
        let mut y: Vec<i64> = b[q * n..q * n + 6].to_vec();
        x.sort();
        y.sort();
        assert_eq!(x, y, "query {q}: the top 6 are re-ordered, not replaced");
        assert_eq!(a[q * n + 6..(q + 1) * n], b[q * n + 6..(q + 1) * n], "beyond K the first-stage order stays");
    }
    let o = run();
    let log = text(&o);
    assert!(o.status.success() && log.matches("finished in an earlier run").count() == 2, "{log}");
}
