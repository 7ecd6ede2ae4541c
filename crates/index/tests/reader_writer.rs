//! A reader racing a writer: while one thread commits hundreds of small batches (which the writer
//! merges as it goes, deleting the merged files), readers open the index again and again. Every
//! open must succeed and see a consistent snapshot: a whole number of batches, every item once and
//! in order, each with its own vector — never a half segment, never a missing file.

use ndarray::Array2;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use vpr_index::Metric;
use vpr_index::{IndexReader, IndexWriter, ModelRecord, Place};

const D: usize = 8;
const BATCH: usize = 3;
const BATCHES: usize = 300;

fn vector(i: usize) -> Vec<f32> {
    (0..D).map(|t| ((i * 31 + t * 7) % 97) as f32 / 97.0 - 0.5).collect()
}

fn batch(b: usize) -> (Array2<f32>, Vec<Place>) {
    let ids: Vec<usize> = (b * BATCH..(b + 1) * BATCH).collect();
    let v = Array2::from_shape_vec((BATCH, D), ids.iter().flat_map(|&i| vector(i)).collect()).unwrap();
    let items = ids.iter().map(|i| Place::new(format!("p{i}"), format!("img/{i}.jpg"))).collect();
    (v, items)
}

#[test]
fn readers_always_see_a_consistent_snapshot_while_a_writer_commits_and_merges() {
    let dir = tempfile::tempdir().unwrap();
    let model = ModelRecord { record: serde_json::json!({"name": "race"}), sha256: "ef".repeat(32) };
    let mut w = IndexWriter::open_or_create(dir.path(), "Flat", Metric::InnerProduct, D, model).unwrap();
    let done = Arc::new(AtomicBool::new(false));
    let opens = Arc::new(AtomicUsize::new(0));
    let readers: Vec<_> = (0..2)
        .map(|_| {
            let (path, done, opens) = (dir.path().to_path_buf(), done.clone(), opens.clone());
            std::thread::spawn(move || {
                let mut last = 0;
                while !done.load(Ordering::Relaxed) {
                    let r = IndexReader::open(&path).unwrap_or_else(|e| panic!("open while the writer commits: {e:#}"));
                    let n = r.len();
                    assert_eq!(n % BATCH, 0, "a whole number of batches, not {n}");
                    assert!(n >= last, "a later snapshot never holds fewer items ({last} -> {n})");
                    last = n;
                    let v = r.vectors().unwrap();
                    for (i, it) in r.items().iter().enumerate() {
                        assert_eq!(it.id, format!("p{i}"), "item {i} in order, once");
                        assert_eq!(v.row(i).to_vec(), vector(i), "item {i} has its own vector");
                    }
                    opens.fetch_add(1, Ordering::Relaxed);
                }
            })
        })
        .collect();
    for b in 0..BATCHES {
        let (v, items) = batch(b);
        assert_eq!(w.add(v.view(), &items).unwrap().added, BATCH);
    }
    done.store(true, Ordering::Relaxed);
    for r in readers {
        r.join().expect("a reader failed");
    }
    let r = IndexReader::open(dir.path()).unwrap();
    assert_eq!(r.len(), BATCH * BATCHES);
    assert!(r.meta().segments.len() < 40, "merged as it went: {} segments", r.meta().segments.len());
    let opens = opens.load(Ordering::Relaxed);
    eprintln!("{opens} consistent opens while {BATCHES} batches were committed and merged");
    assert!(opens > 20, "the readers raced the writer ({opens} opens)");
}
