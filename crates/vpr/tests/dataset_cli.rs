//! `vpr dataset`: a folder of phone photos with EXIF GPS becomes a database that is indexed and
//! locates a held-out photo of the same street; a panorama becomes views that index as they are;
//! a plan covers the Daejeon520 box.

mod common;
use common::{run, s, shared, text};

#[test]
fn lund_photos_imported_from_exif_are_indexed_and_locate_a_held_out_photo() {
    let t = tempfile::tempdir().unwrap();
    let db = t.path().join("lund-db");
    std::fs::create_dir_all(&db).unwrap();
    for e in std::fs::read_dir(shared("lund-exif")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "jpg") {
            std::fs::copy(&p, db.join(p.file_name().unwrap())).unwrap();
        }
    }
    let query = t.path().join("query.jpg");
    std::fs::rename(db.join("15.jpg"), &query).unwrap();
    let o = run(&["dataset", "import", "--exif", s(&db), "--out", s(&db)]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("28 photos placed by EXIF GPS"), "{}", text(&o));
    let model = t.path().join("lund.vprm");
    // Training images are positional, as describe and query take them; without any it says so.
    let o = run(&["train", "--pipeline", "vlad", "--out", s(&model)]);
    assert!(!o.status.success() && text(&o).contains("no training images"), "{}", text(&o));
    let o = run(&["train", s(&db), "--pipeline", "vlad", "--out", s(&model)]);
    assert!(o.status.success(), "{}", text(&o));
    let idx = t.path().join("lund.idx");
    let o = run(&["index", "build", "--model", s(&model), "--dataset", s(&db), "--out", s(&idx)]);
    assert!(o.status.success(), "{}", text(&o));
    let json = t.path().join("q.json");
    let o = run(&["query", "--index", s(&idx), s(&query), "--json", s(&json)]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("photo GPS"), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let err = v[0]["exif_gps"]["estimate_error_m"].as_f64().expect("estimate error against the photo's GPS");
    // The photos are a few metres apart along one ~150 m street: the held-out one is placed on its
    // stretch of street, not merely somewhere in the set.
    assert!(err < 30.0, "estimate {err:.1} m from the photo's own GPS\n{}", text(&o));
}

#[test]
fn a_panorama_is_cropped_into_views_that_index_as_they_are() {
    let t = tempfile::tempdir().unwrap();
    // A real photo wrapped into a 2:1 canvas stands in for a panorama (its content only needs to
    // be an image the CNN can describe).
    let photo = image::open(shared("lund-exif/01.jpg")).unwrap().to_rgb8();
    let pano = image::imageops::resize(&photo, 1024, 512, image::imageops::FilterType::Triangle);
    let pdir = t.path().join("panos");
    std::fs::create_dir_all(&pdir).unwrap();
    pano.save(pdir.join("p1.png")).unwrap();
    image::imageops::flip_horizontal(&pano).save(pdir.join("p2.png")).unwrap();
    let csv = t.path().join("panos.csv");
    std::fs::write(&csv, "path,lat,lon,heading\np1.png,55.6981,13.1953,0\np2.png,55.6982,13.1952,180\n").unwrap();
    let out = t.path().join("views");
    let o = run(&["dataset", "crop", s(&pdir), "--positions", s(&csv), "--yaws", "4", "--size", "128", "--out", s(&out)]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("2 panoramas -> 8 views (8 written, 0 already there)"), "{}", text(&o));
    let o = run(&["dataset", "crop", s(&pdir), "--positions", s(&csv), "--yaws", "4", "--size", "128", "--out", s(&out)]);
    assert!(text(&o).contains("(0 written, 8 already there)"), "a rerun resumes: {}", text(&o));
    let manifest = std::fs::read_to_string(out.join("database.csv")).unwrap();
    assert!(manifest.contains("images/p2_y090_p+10.jpg,55.6982000,13.1952000,270.00,10.00,p2"), "{manifest}");
    let model = t.path().join("v.vprm");
    let o = run(&["train", "--images", s(&out.join("images")), "--pipeline", "gem", "--out", s(&model)]);
    assert!(o.status.success(), "{}", text(&o));
    let idx = t.path().join("v.idx");
    let o = run(&["index", "build", "--model", s(&model), "--dataset", s(&out), "--out", s(&idx)]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("8 images"), "{}", text(&o));
}

#[test]
fn a_plan_of_the_daejeon520_box_writes_points_and_a_picture() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("plan.csv");
    // The Daejeon520 positions' bounding box (rounded outwards).
    let o = run(&["dataset", "plan", "--area", "36.3201,127.3464,36.3663,127.4103", "--spacing", "50", "--out", s(&out)]);
    assert!(o.status.success(), "{}", text(&o));
    let rows = std::fs::read_to_string(&out).unwrap().lines().count() - 1;
    // ~29.3 km^2 at one point per 2,500 m^2.
    assert!((11_500..12_000).contains(&rows), "{rows} points\n{}", text(&o));
    assert!(t.path().join("plan.png").exists() && t.path().join("plan.svg").exists());
    let o = run(&["dataset", "plan", "--area", "1,2,3", "--out", s(&out)]);
    assert!(!o.status.success());
    assert!(text(&o).contains("1,2,3"), "{}", text(&o));
}

#[path = "../../collect/tests/mock/mod.rs"]
mod mock;

#[test]
fn a_street_view_fetch_from_a_mock_service_is_indexed_as_it_is() {
    let m = mock::start();
    let t = tempfile::tempdir().unwrap();
    let plan = t.path().join("plan.csv");
    let o = run(&["dataset", "plan", "--area", "55.6980,13.1950,55.6990,13.1960", "--spacing", "40", "--out", s(&plan)]);
    assert!(o.status.success(), "{}", text(&o));
    let out = t.path().join("sv");
    let fetch_into = |key: &str, out: &std::path::Path| {
        common::vpr()
            .args(["dataset", "fetch", "--source", "streetview", "--plan", s(&plan), "--yaws", "4", "--out", s(out)])
            .env("GOOGLE_MAPS_API_KEY", key)
            .env("VPR_STREETVIEW_URL", &m.base)
            .output()
            .unwrap()
    };
    let o = fetch_into(mock::KEY, &out);
    assert!(o.status.success(), "{}", text(&o));
    assert!(!text(&o).contains(mock::KEY), "the key was printed: {}", text(&o));
    let again = fetch_into(mock::KEY, &out);
    assert!(text(&again).contains("0 points fetched") && text(&again).contains("0 new images"), "a rerun refetches: {}", text(&again));
    let bad = fetch_into("nope", &t.path().join("sv-bad"));
    assert!(!bad.status.success() && text(&bad).contains("GOOGLE_MAPS_API_KEY"), "{}", text(&bad));
    let rows = std::fs::read_to_string(out.join("database.csv")).unwrap().lines().count() - 1;
    assert!(rows >= 8, "{rows} views\n{}", text(&o));
    let model = t.path().join("sv.vprm");
    let o = run(&["train", "--images", s(&out.join("images")), "--pipeline", "gem", "--out", s(&model)]);
    assert!(o.status.success(), "{}", text(&o));
    let idx = t.path().join("sv.idx");
    let o = run(&["index", "build", "--model", s(&model), "--dataset", s(&out), "--out", s(&idx)]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains(&format!("{rows} images")), "{}", text(&o));
}
