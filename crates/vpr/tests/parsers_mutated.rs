//! The short fuzz run inside the tests: every parser the libFuzzer targets in `fuzz/` exercise is
//! fed thousands of mutations of real files from `../shared/data` (bit flips, bytes set to
//! 0/0xff/random, truncations, duplicated and inserted runs), from a fixed seed so a run is the
//! same run everywhere. A parser may refuse any input; it must not panic. A panicking input is
//! written to target/tmp/mutated-<parser>-<n>.bin and named in the failure. (The long runs are
//! `cd fuzz && ./run-all.sh 600`, on nightly; this one runs on stable, in seconds.)

mod common;

use common::shared;
use std::path::PathBuf;

/// xorshift64*: small, fixed, good enough to pick mutations.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn mutate(seed: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        if v.is_empty() {
            v.push(rng.next() as u8);
            continue;
        }
        let i = rng.below(v.len());
        match rng.below(7) {
            0 => v[i] ^= 1 << rng.below(8),
            1 => v[i] = 0,
            2 => v[i] = 0xff,
            3 => v[i] = rng.next() as u8,
            4 => v.truncate(i),
            5 => {
                let n = 1 + rng.below(64.min(v.len() - i));
                let run: Vec<u8> = v[i..i + n].to_vec();
                let at = rng.below(v.len());
                v.splice(at..at, run);
            }
            _ => {
                let run: Vec<u8> = (0..1 + rng.below(16)).map(|_| rng.next() as u8).collect();
                v.splice(i..i, run);
            }
        }
    }
    v
}

/// Runs `parse` on `n` mutations of the seeds; fails naming the first input that panics.
fn campaign(name: &str, seeds: &[Vec<u8>], n: usize, parse: impl Fn(&[u8])) {
    assert!(!seeds.is_empty(), "{name}: no seed files");
    let mut rng = Rng(0x5eed_0000 ^ name.bytes().fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64)));
    // The quiet hook: panics are reported below, with their input.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    let mut failure = None;
    for k in 0..n {
        let input = mutate(&seeds[k % seeds.len()], &mut rng);
        if let Err(e) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| parse(&input))) {
            let msg = e.downcast_ref::<String>().cloned().or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default();
            let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("mutated-{name}-{k}.bin"));
            std::fs::write(&out, &input).unwrap();
            failure = Some(format!("{name}: mutation {k} panicked ({msg}); input in {}", out.display()));
            break;
        }
    }
    std::panic::set_hook(hook);
    if let Some(f) = failure {
        panic!("{f}");
    }
}

fn files(dir: &str, exts: &[&str], max: usize, max_bytes: u64) -> Vec<Vec<u8>> {
    let mut paths: Vec<PathBuf> = Vec::new();
    let mut stack = vec![shared(dir)];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().path()) {
            if e.is_dir() {
                stack.push(e);
            } else if exts.iter().any(|x| e.extension().is_some_and(|ext| ext.eq_ignore_ascii_case(x))) && e.metadata().unwrap().len() <= max_bytes {
                paths.push(e);
            }
        }
    }
    paths.sort();
    paths.truncate(max);
    paths.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

#[test]
fn photo_parsers_survive_mutated_real_files() {
    // EXIF: the Lund phone photos and the Tokyo photo carry GPS blocks; only their first 64 KiB
    // (where EXIF lives) is mutated, so the parser sees its real structure damaged.
    let photos: Vec<Vec<u8>> = files("lund-exif", &["jpg"], 8, 1 << 24).into_iter().map(|b| b[..b.len().min(64 << 10)].to_vec()).collect();
    campaign("exif", &photos, 4000, |d| {
        let _ = vpr_data::exif::read_image_bytes(d);
        let _ = vpr_data::exif::parse(d);
    });
    // Decoding under the upload limits: small real images (decoding is the slow part).
    let small = files("sf-toy/queries", &["jpg", "png"], 4, 200 << 10);
    let limits = vpr_data::ImageLimits { max_side: 4096, max_pixels: 4_000_000 };
    campaign("image_decode", &small, 150, |d| {
        let _ = vpr_data::image_io::decode_rgb(d, limits);
    });
}

#[test]
fn array_and_dataset_parsers_survive_mutated_real_files() {
    let npy = files("ground-truth-only", &["npy"], 6, 1 << 20);
    campaign("npy", &npy, 4000, |d| {
        let _ = vpr_data::npy::from_bytes::<f32>(d);
        let _ = vpr_data::npy::from_bytes::<i64>(d);
    });
    let objects = files("corridor", &["npy"], 4, 1 << 20);
    campaign("npy_object", &objects, 4000, |d| {
        let _ = vpr_dataset::npy_object::parse_header(d);
        let _ = vpr_dataset::npy_object::object_array_from_bytes(d);
    });
    let mats: Vec<Vec<u8>> = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/../dataset/tests/data"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mat"))
        .map(|p| std::fs::read(p).unwrap())
        .collect();
    campaign("mat5", &mats, 4000, |d| {
        let _ = vpr_dataset::mat5::read(d);
    });
    // The importers read files: a gt.csv and a database.csv, mutated and written where the
    // importer looks.
    let dir = tempfile::tempdir().unwrap();
    let gt = vec![std::fs::read(shared("gardens-point-mini/gt.csv")).unwrap()];
    campaign("gt_csv", &gt, 500, |d| {
        std::fs::write(dir.path().join("gt.csv"), d).unwrap();
        let _ = vpr_dataset::import(dir.path(), None);
    });
    let db = vec![std::fs::read(shared("ground-truth-only/daejeon520/database.csv")).unwrap()[..4000].to_vec()];
    let dir2 = tempfile::tempdir().unwrap();
    campaign("database_csv", &db, 500, |d| {
        std::fs::write(dir2.path().join("database.csv"), d).unwrap();
        let _ = vpr_dataset::import(dir2.path(), None);
    });
}

#[test]
fn model_index_and_upload_parsers_survive_mutated_real_files() {
    // A real model file (16-D, trained on sf-toy with the real weights) and a real serialised
    // search structure.
    let d = tempfile::tempdir().unwrap();
    let model = d.path().join("m.vprm");
    let o = common::vpr().args(["train", "--pipeline", "effnet-lite0/s16/top200/pca16 | vlad(k=4) | none", "--kmeans-iters", "4", "--out"]).arg(&model).arg(shared("sf-toy/database")).output().unwrap();
    assert!(o.status.success(), "{}", common::text(&o));
    let model_bytes = std::fs::read(&model).unwrap();
    campaign("model", &[model_bytes], 3000, |b| {
        let _ = vpr_pool::model::Model::from_bytes(b);
    });
    let vectors = ndarray::Array2::from_shape_fn((300, 16), |(i, j)| ((i * 7 + j * 13) % 17) as f32 / 17.0 - 0.5);
    let mut seeds = Vec::new();
    for factory in ["Flat", "PQ4", "IVF8,PQ4+R", "OPQ4,IVF8,PQ4"] {
        let spec: vpr_index::IndexSpec = factory.parse().unwrap();
        let mut idx = vpr_index::Index::train(spec, vectors.as_slice().unwrap(), 16, vpr_index::Metric::InnerProduct, 1).unwrap();
        idx.add(vectors.view()).unwrap();
        seeds.push(idx.to_bytes());
    }
    campaign("index", &seeds, 2000, |b| {
        let _ = vpr_index::Index::from_bytes(b, "mutated");
    });
    // The upload path: a real multipart form around a real photo, and its Content-Type.
    let photo = std::fs::read(shared("sf-toy/queries/q1.jpg")).unwrap();
    let mut form = b"--XyZ\r\nContent-Disposition: form-data; name=\"top\"\r\n\r\n5\r\n--XyZ\r\nContent-Disposition: form-data; name=\"image\"; filename=\"q1.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n".to_vec();
    form.extend_from_slice(&photo[..photo.len().min(4000)]);
    form.extend_from_slice(b"\r\n--XyZ--\r\n");
    let mut form_headers = vpr_server::http::HeaderMap::new();
    form_headers.insert(vpr_server::http::header::CONTENT_TYPE, vpr_server::http::HeaderValue::from_static("multipart/form-data; boundary=XyZ"));
    campaign("upload", &[form], 3000, |b| {
        let _ = vpr_server::parse_upload(&form_headers, b.to_vec().into(), 1 << 20);
    });
    campaign("upload_content_type", &[b"multipart/form-data; boundary=XyZ".to_vec(), b"image/jpeg; charset=x".to_vec()], 3000, |ct| {
        let mut h = vpr_server::http::HeaderMap::new();
        if let Ok(v) = vpr_server::http::HeaderValue::from_bytes(ct) {
            h.insert(vpr_server::http::header::CONTENT_TYPE, v);
        }
        let _ = vpr_server::parse_upload(&h, b"--XyZ--\r\n".to_vec().into(), 1 << 20);
    });
}
