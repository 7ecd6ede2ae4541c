//! `vpr index` and `vpr query` on real images and real weights: build, query, info, resume after
//! SIGKILL at random points, and corrupted index files.

mod common;

use common::{run as vpr, s, shared, text};

use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn train(images: &Path, pipeline: &str, out: &Path) {
    let o = vpr(&["train", "--images", s(images), "--pipeline", pipeline, "--kmeans-iters", "8", "--out", s(out)]);
    assert!(o.status.success(), "{}", text(&o));
}

#[test]
fn build_query_and_info_on_gardens_point() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("gp.vprm");
    train(&shared("gardens-point-mini/ref"), "effnet-lite0/s16/top500/pca40 | vlad(k=16) | none", &model);
    let index = d.path().join("gp-index");
    let o = vpr(&["index", "build", "--model", s(&model), "--dataset", s(&shared("gardens-point-mini")), "--out", s(&index), "--commit-every", "3"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("10 images (10 added, 0 already there, 0 failed)"), "{}", text(&o));

    let o = vpr(&["index", "info", "--index", s(&index), "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(info["images"], 10);
    assert_eq!(info["segments"], 4, "10 images committed 3 at a time");
    assert_eq!(info["with_frame"], 10, "gt.csv sequences carry frame numbers");
    assert_eq!(info["factory"], "Flat");
    assert_eq!(info["dim"], 640);

    // Building again is a no-op: everything is already committed.
    let o = vpr(&["index", "build", "--model", s(&model), "--dataset", s(&shared("gardens-point-mini")), "--out", s(&index)]);
    assert!(o.status.success() && text(&o).contains("(0 added, 10 already there"), "{}", text(&o));

    // The database images themselves, as queries, must come back first with similarity 1: the
    // query path (decode, resize, CNN, selection, pooling, search) is the one the build used.
    let json = d.path().join("q.json");
    let csv = d.path().join("q.csv");
    let pairs = d.path().join("pairs.txt");
    let o = vpr(&["query", "--index", s(&index), s(&shared("gardens-point-mini/ref")), "--top", "3", "--json", s(&json), "--csv", s(&csv), "--pairs", s(&pairs)]);
    assert!(o.status.success(), "{}", text(&o));
    let res: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(res.len(), 10);
    for r in &res {
        let q = Path::new(r["query"].as_str().unwrap()).file_name().unwrap().to_string_lossy().into_owned();
        let m = r["matches"].as_array().unwrap();
        assert_eq!(m.len(), 3);
        assert_eq!(m[0]["id"], format!("ref/{q}"), "{}", text(&o));
        assert!(m[0]["score"].as_f64().unwrap() > 0.999, "{}", text(&o));
        assert!(m[1]["score"].as_f64().unwrap() < 0.999 && m[1]["score"].as_f64() >= m[2]["score"].as_f64(), "{}", text(&o));
        assert!(r["estimate"].is_null(), "frames only: no lat/lon estimate");
    }
    assert_eq!(std::fs::read_to_string(&csv).unwrap().lines().count(), 1 + 30);
    // The pairs file: three `query database` lines per query, best first, so each query's
    // first pair is the database copy of itself.
    let pairs = std::fs::read_to_string(&pairs).unwrap();
    let lines: Vec<Vec<&str>> = pairs.lines().map(|l| l.split(' ').collect()).collect();
    assert_eq!(lines.len(), 30, "{pairs}");
    for chunk in lines.chunks(3) {
        assert!(chunk.iter().all(|l| l.len() == 2 && l[0] == chunk[0][0]), "{pairs}");
        let q = Path::new(chunk[0][0]).file_name().unwrap();
        assert_eq!(Path::new(chunk[0][1]).file_name().unwrap(), q, "{pairs}");
        assert_ne!(chunk[1][1], chunk[0][1], "{pairs}");
    }

    // A path the pairs format cannot hold (white space) is an error naming it, after the CSV
    // is written, and no pairs file is left half-written.
    let spaced = d.path().join("my photo.jpg");
    std::fs::copy(shared("gardens-point-mini/query/0.jpg"), &spaced).unwrap();
    let (csv2, pairs2) = (d.path().join("q2.csv"), d.path().join("pairs2.txt"));
    let o = vpr(&["query", "--index", s(&index), s(&spaced), "--csv", s(&csv2), "--pairs", s(&pairs2)]);
    assert!(!o.status.success() && text(&o).contains("my photo.jpg") && text(&o).contains("white space"), "{}", text(&o));
    assert!(csv2.is_file() && !pairs2.exists(), "{}", text(&o));

    // A query image that cannot be decoded is an error naming it; the others still answer.
    let bad = d.path().join("broken.jpg");
    std::fs::write(&bad, b"\xff\xd8\xff garbage").unwrap();
    let o = vpr(&["query", "--index", s(&index), s(&bad), s(&shared("gardens-point-mini/query/0.jpg"))]);
    assert!(o.status.success() && text(&o).contains("broken.jpg"), "{}", text(&o));
    assert!(!text(&o).contains("panicked"));

    // Adding with another model is refused; a damaged segment file is named.
    let other = d.path().join("other.vprm");
    train(&shared("gardens-point-mini/query"), "effnet-lite0/s16/top500/pca40 | vlad(k=16) | none", &other);
    let o = vpr(&["index", "add", "--index", s(&index), "--images", s(&shared("gardens-point-mini/query"))]);
    assert!(o.status.success() && text(&o).contains("20 images (10 added"), "{}", text(&o));
    let o = vpr(&["index", "build", "--model", s(&other), "--images", s(&shared("gardens-point-mini/query")), "--out", s(&index)]);
    assert!(!o.status.success() && text(&o).contains("another model"), "{}", text(&o));
    let seg = std::fs::read_dir(&index).unwrap().map(|e| e.unwrap().path()).find(|p| p.extension().is_some_and(|e| e == "vec")).unwrap();
    let mut bytes = std::fs::read(&seg).unwrap();
    let n = bytes.len();
    bytes[n - 5] ^= 0x10;
    std::fs::write(&seg, &bytes).unwrap();
    for args in [vec!["index", "info", "--index", s(&index)], vec!["query", "--index", s(&index), s(&bad)]] {
        let o = vpr(&args);
        let name = seg.file_name().unwrap().to_string_lossy().into_owned();
        assert!(!o.status.success() && text(&o).contains(&name) && text(&o).contains("checksum"), "{}", text(&o));
    }
    std::fs::write(&seg, &bytes[..n / 2]).unwrap();
    let o = vpr(&["index", "info", "--index", s(&index)]);
    assert!(!o.status.success() && text(&o).contains("truncated"), "{}", text(&o));
}

/// `vpr describe` on one machine, `vpr index build --descriptors` on another: the index holds
/// the same images at the same positions and answers queries exactly as one built from the
/// images; wrong inputs are refused by name.
#[test]
fn an_index_built_from_described_rows_answers_like_one_built_from_images() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("sf.vprm");
    train(&shared("sf-toy/database"), "effnet-lite0/s16/top500/pca40 | vlad(k=16) | none", &model);
    let db = shared("sf-toy/database");
    let positions = d.path().join("positions.csv");
    // Positions by file name, for every sf-toy image (made up: the set has none), so the
    // descriptor path's position matching is checked too.
    let names: Vec<String> = std::fs::read_dir(&db).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    let mut csv = String::from("path,lat,lon\n");
    for (i, n) in names.iter().enumerate() {
        csv.push_str(&format!("{n},{},{}\n", 37.77 + i as f64 * 1e-4, -122.42));
    }
    std::fs::write(&positions, csv).unwrap();
    let from_images = d.path().join("from-images");
    let o = vpr(&["index", "build", "--model", s(&model), "--images", s(&db), "--positions", s(&positions), "--out", s(&from_images)]);
    assert!(o.status.success(), "{}", text(&o));
    let npy = d.path().join("rows.npy");
    let o = vpr(&["describe", "--model", s(&model), "--out", s(&npy), s(&db)]);
    assert!(o.status.success(), "{}", text(&o));
    let from_rows = d.path().join("from-rows");
    let o = vpr(&["index", "build", "--model", s(&model), "--descriptors", s(&npy), "--positions", s(&positions), "--out", s(&from_rows), "--commit-every", "5"]);
    assert!(o.status.success() && text(&o).contains(&format!("{} images ({} added", names.len(), names.len())), "{}", text(&o));
    let info = |idx: &Path| -> serde_json::Value {
        let o = vpr(&["index", "info", "--index", s(idx), "--json"]);
        serde_json::from_slice(&o.stdout).unwrap()
    };
    assert_eq!(info(&from_rows)["with_position"], names.len(), "positions matched by file name");
    // Resumable like a build from images: a second run adds nothing.
    let o = vpr(&["index", "build", "--model", s(&model), "--descriptors", s(&npy), "--out", s(&from_rows)]);
    assert!(o.status.success() && text(&o).contains("(0 added"), "{}", text(&o));
    // `index add` takes described rows too (a share described elsewhere): the tokyo image's row.
    let tokyo = d.path().join("tokyo.npy");
    let o = vpr(&["describe", "--model", s(&model), "--out", s(&tokyo), s(&shared("tokyo-pair/database"))]);
    assert!(o.status.success(), "{}", text(&o));
    let o = vpr(&["index", "add", "--index", s(&from_rows), "--descriptors", s(&tokyo)]);
    assert!(o.status.success() && text(&o).contains(&format!("{} images (1 added", names.len() + 1)), "{}", text(&o));
    let o = vpr(&["index", "add", "--index", s(&from_images), "--images", s(&shared("tokyo-pair/database"))]);
    assert!(o.status.success(), "{}", text(&o));
    let query = |idx: &Path| -> Vec<(String, f64)> {
        let json = idx.with_extension("json");
        let o = vpr(&["query", "--index", s(idx), s(&shared("tokyo-pair/query/tokyo_query.jpg")), s(&shared("sf-toy/database")), "--top", "5", "--json", s(&json)]);
        assert!(o.status.success(), "{}", text(&o));
        let res: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
        res.iter()
            .flat_map(|r| r["matches"].as_array().unwrap().iter().map(|m| (Path::new(m["id"].as_str().unwrap()).file_name().unwrap().to_string_lossy().into_owned(), m["score"].as_f64().unwrap())).collect::<Vec<_>>())
            .collect()
    };
    let (a, b) = (query(&from_images), query(&from_rows));
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!(x.0 == y.0 && (x.1 - y.1).abs() < 1e-5, "{a:?}\n{b:?}");
    }

    // Rows of another dimension (another model) are refused, naming both numbers; so are a
    // missing row list, a row count that disagrees with it, and asking for re-ranking.
    let other = d.path().join("other.vprm");
    train(&shared("sf-toy/database"), "effnet-lite0/s16/top500/pca40 | vlad(k=8) | none", &other);
    let o = vpr(&["index", "build", "--model", s(&other), "--descriptors", s(&npy), "--out", s(&d.path().join("x1"))]);
    assert!(!o.status.success() && text(&o).contains("640 dimensions") && text(&o).contains("320"), "{}", text(&o));
    assert!(!d.path().join("x1").exists(), "nothing is created for rows that do not fit the model");
    std::fs::rename(npy.with_extension("txt"), d.path().join("moved.txt")).unwrap();
    let o = vpr(&["index", "build", "--model", s(&model), "--descriptors", s(&npy), "--out", s(&d.path().join("x2"))]);
    assert!(!o.status.success() && text(&o).contains("rows.txt"), "{}", text(&o));
    std::fs::write(npy.with_extension("txt"), "a.jpg\nb.jpg\n").unwrap();
    let o = vpr(&["index", "build", "--model", s(&model), "--descriptors", s(&npy), "--out", s(&d.path().join("x3"))]);
    assert!(!o.status.success() && text(&o).contains("lists 2 images"), "{}", text(&o));
    std::fs::rename(d.path().join("moved.txt"), npy.with_extension("txt")).unwrap();
    let o = vpr(&["index", "build", "--model", s(&model), "--descriptors", s(&npy), "--rerank", "rerank(xfeat;k=10)", "--out", s(&d.path().join("x4"))]);
    assert!(!o.status.success() && text(&o).contains("cannot re-rank"), "{}", text(&o));
    assert!(!text(&o).contains("panicked"));
}

/// The disk fills up during `vpr index build`: the write that does not fit fails with an error
/// naming the file, what was committed stays readable, and a rerun with room resumes and holds
/// every image once. (Simulated with a file-size limit, `ulimit -f` with SIGXFSZ ignored, so a
/// write past it fails with EFBIG as a full disk fails with ENOSPC: both are the same failed
/// write to vpr, and the limit needs no privileges. Two cases: a segment file that does not
/// fit, and later a `meta.json` commit that does not.)
#[test]
fn a_full_disk_during_a_build_is_a_clear_error_and_the_build_resumes() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("gp.vprm");
    train(&shared("gardens-point-mini/ref"), "effnet-lite0/s16/top500/pca40 | vlad(k=16) | none", &model);
    let index = d.path().join("idx");
    let refs = shared("gardens-point-mini/ref");
    let first4: Vec<String> = (0..4).map(|i| s(&refs.join(format!("{i}.jpg"))).to_string()).collect();
    let mut args = vec!["index", "build", "--model", s(&model), "--out", s(&index), "--commit-every", "1", "--images"];
    args.extend(first4.iter().map(String::as_str));
    let o = vpr(&args);
    assert!(o.status.success(), "{}", text(&o));
    let images = |idx: &Path| -> u64 {
        let o = vpr(&["index", "info", "--index", s(idx), "--json"]);
        assert!(o.status.success(), "the index stays readable: {}", text(&o));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["images"].as_u64().unwrap()
    };
    let bin = env!("CARGO_BIN_EXE_vpr");
    // (limit in KiB, the file whose write fails, images committed before it)
    for (kib, file, kept) in [(2, ".vec", 4), (3, "meta.json", 8)] {
        let cmd = format!("trap '' XFSZ; ulimit -f {kib}; exec '{bin}' index build --model '{}' --images '{}' --out '{}' --commit-every 1", s(&model), s(&refs), s(&index));
        let o = Command::new("bash").args(["-c", &cmd]).output().unwrap();
        assert!(!o.status.success(), "{}", text(&o));
        let err = text(&o);
        assert!(err.contains("error:") && err.contains(file) && err.contains("os error 27"), "names the file that did not fit: {err}");
        assert!(!err.contains("panicked"), "{err}");
        assert_eq!(images(&index), kept, "{err}");
    }
    let o = vpr(&["index", "build", "--model", s(&model), "--images", s(&refs), "--out", s(&index), "--commit-every", "1"]);
    assert!(o.status.success() && text(&o).contains("10 images (2 added, 8 already there, 0 failed)"), "{}", text(&o));
    // Every image once: each database image finds itself first.
    let json = d.path().join("q.json");
    let o = vpr(&["query", "--index", s(&index), s(&refs), "--top", "1", "--json", s(&json)]);
    assert!(o.status.success(), "{}", text(&o));
    let res: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let found: HashSet<String> = res.iter().map(|r| r["matches"][0]["id"].as_str().unwrap().to_string()).collect();
    assert_eq!(found.len(), 10, "{found:?}");
}

/// An index built with `--rerank` keeps every image's XFeat features (reported by `index info`)
/// and re-ranks queries with them by default; `--no-rerank` gives the first-stage order; an index
/// without stored features refuses `--rerank` with a clear error.
#[test]
fn an_index_with_local_features_re_ranks_queries() {
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("gp.vprm");
    train(&shared("gardens-point-mini/ref"), "spoc", &model);
    let plain = d.path().join("plain");
    let o = vpr(&["index", "build", "--model", s(&model), "--dataset", s(&shared("gardens-point-mini")), "--out", s(&plain)]);
    assert!(o.status.success(), "{}", text(&o));
    let o = vpr(&["query", "--index", s(&plain), "--rerank", "rerank(xfeat;k=5)", s(&shared("gardens-point-mini/query/0.jpg"))]);
    assert!(!o.status.success() && text(&o).contains("stores no local features") && text(&o).contains("--rerank"), "{}", text(&o));

    let index = d.path().join("rr");
    let o = vpr(&[
        "index", "build", "--model", s(&model), "--dataset", s(&shared("gardens-point-mini")), "--out", s(&index), "--rerank", "rerank(xfeat;k=5;n=256)",
        "--commit-every", "4",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = vpr(&["index", "info", "--index", s(&index), "--json"]);
    let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(info["local_features"]["rerank"], "rerank(xfeat;k=5;n=256)");
    assert_eq!(info["local_features"]["dim"], 64);
    let per_image = info["local_features"]["bytes_per_image"].as_u64().unwrap();
    assert!(per_image > 1000 && per_image <= 8 + 256 * 76 + 16, "{per_image} bytes per image");

    let q = shared("gardens-point-mini/ref");
    let json = d.path().join("rr.json");
    let o = vpr(&["query", "--index", s(&index), s(&q), "--top", "3", "--json", s(&json)]);
    assert!(o.status.success(), "{}", text(&o));
    let res: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    for r in &res {
        let name = Path::new(r["query"].as_str().unwrap()).file_name().unwrap().to_string_lossy().into_owned();
        // A database image as query verifies against itself with hundreds of inliers.
        assert_eq!(r["matches"][0]["id"], format!("ref/{name}"));
        // Its score: the best global score (0 sigma below itself) + the full inlier bonus, 6.
        assert!((r["matches"][0]["score"].as_f64().unwrap() - 6.0).abs() < 1e-3, "verified: the full bonus: {}", r["matches"][0]);
        assert!(r["timings"]["rerank_ms"].as_f64().unwrap() > 0.0);
    }
    let o = vpr(&["query", "--index", s(&index), "--no-rerank", s(&shared("gardens-point-mini/ref/3.jpg")), "--json", s(&json)]);
    assert!(o.status.success(), "{}", text(&o));
    let res: Vec<serde_json::Value> = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(res[0]["timings"]["rerank_ms"].as_f64(), Some(0.0));
    assert!(res[0]["matches"][0]["score"].as_f64().unwrap() <= 1.0 + 1e-6);
    // Asking for more features than the index keeps is refused.
    let o = vpr(&["query", "--index", s(&index), "--rerank", "rerank(xfeat;k=5;n=2048)", s(&shared("gardens-point-mini/ref/3.jpg"))]);
    assert!(!o.status.success() && text(&o).contains("needs other ones"), "{}", text(&o));
}

/// A small deterministic generator for kill times (seeded from the clock, printed on failure).
struct Lcg(u64);
impl Lcg {
    fn next(&mut self, lo: u64, hi: u64) -> u64 {
        self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        lo + (self.0 >> 33) % (hi - lo)
    }
}

#[test]
fn build_killed_at_random_points_resumes_with_every_image_once() {
    let d = tempfile::tempdir().unwrap();
    // 600 Nordland summer thumbnails: small enough for many commits in a few seconds.
    let all: Vec<PathBuf> = (1..=600).map(|i| shared(&format!("nordland-thumbs/nordland_trimmed/summer/images-{:05}.png", i * 10))).collect();
    let list = d.path().join("db.txt");
    std::fs::write(&list, all.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join("\n")).unwrap();
    let model = d.path().join("gem.vprm");
    train(&shared("gardens-point-mini/ref"), "gem", &model);
    let index = d.path().join("idx");
    let build = ["index", "build", "--model", s(&model), "--images", s(&list), "--out", s(&index), "--commit-every", "5", "--batch", "5", "--threads", "1"];

    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64;
    let mut rng = Lcg(seed);
    let mut kills = 0;
    let mut mid_build_kills = 0;
    let mut finished = false;
    let held = |dir: &Path| vpr_index::IndexReader::open(dir).map(|r| r.len()).unwrap_or(0);
    for round in 0..10 {
        let mut child = Command::new(env!("CARGO_BIN_EXE_vpr")).args(build).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
        let before = held(&index);
        // The first rounds are killed at a random moment shortly after the build commits
        // something new (so every kill lands mid-build, between or inside commits, whatever the
        // machine's speed); the last round runs to the end.
        if round < 4 {
            let t = Instant::now();
            while child.try_wait().unwrap().is_none() && held(&index) <= before && t.elapsed() < Duration::from_secs(120) {
                std::thread::sleep(Duration::from_millis(2));
            }
            std::thread::sleep(Duration::from_millis(rng.next(0, 60)));
            if child.try_wait().unwrap().is_none() {
                child.kill().unwrap(); // SIGKILL
                child.wait().unwrap();
                kills += 1;
                let now = held(&index);
                mid_build_kills += (now > 0 && now < all.len()) as usize;
                continue;
            }
        }
        let st = child.wait().unwrap();
        assert!(st.success(), "build failed on its own in round {round} (seed {seed})");
        finished = true;
        break;
    }
    assert!(finished, "the build never finished (seed {seed})");
    assert!(mid_build_kills >= 3, "{kills} kills, {mid_build_kills} after a partial commit: the test did not interrupt the build (seed {seed})");
    // One more run must find nothing to do.
    let o = vpr(&build);
    assert!(o.status.success() && text(&o).contains("600 images (0 added, 600 already there, 0 failed)"), "seed {seed}: {}", text(&o));

    // Every image exactly once, checksums verified by the reader, no leftover files.
    let r = vpr_index::IndexReader::open(&index).unwrap();
    assert_eq!(r.len(), 600, "seed {seed}");
    let ids: HashSet<&str> = r.items().iter().map(|m| m.id.as_str()).collect();
    assert_eq!(ids.len(), 600, "seed {seed}: duplicated items");
    let want: HashSet<String> = all.iter().map(|p| p.display().to_string()).collect();
    assert_eq!(ids.iter().map(|s| s.to_string()).collect::<HashSet<_>>(), want, "seed {seed}");

    // The interrupted index holds the same vectors as one built in a single go.
    let clean = d.path().join("clean");
    let mut once = build.to_vec();
    once[7] = s(&clean);
    let o = vpr(&once);
    assert!(o.status.success(), "{}", text(&o));
    let c = vpr_index::IndexReader::open(&clean).unwrap();
    let (va, vb) = (r.vectors().unwrap(), c.vectors().unwrap());
    let by_id: std::collections::HashMap<&str, usize> = c.items().iter().enumerate().map(|(i, m)| (m.id.as_str(), i)).collect();
    for (i, m) in r.items().iter().enumerate() {
        let j = by_id[m.id.as_str()];
        let diff = va.row(i).iter().zip(vb.row(j)).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-5, "{}: differs by {diff} (seed {seed})", m.id);
    }
    let files: Vec<String> = std::fs::read_dir(&index).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    let segs = r.meta().segments.len();
    assert!(segs <= vpr_index::store::MAX_SEGMENTS, "{segs} segments: 120 commits must have been merged");
    assert_eq!(files.iter().filter(|f| f.starts_with("seg-")).count(), 2 * segs, "leftover files after {kills} kills: {files:?}");
    eprintln!("{kills} SIGKILLs ({mid_build_kills} mid-build, seed {seed}), {segs} segments, every image once");
}
