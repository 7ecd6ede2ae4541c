//! Ground-truth statements computed on the real files in /work/shared/data (read in place).
//! Run with `--nocapture` to see the figures.

use std::path::{Path, PathBuf};

use vpr_dataset::{agreement, from_positions, from_positions_multi, import, Format, Positives, TruthSource, TruthUsed};
use vpr_eval::{evaluate, EvalConfig, MetricsConfig};
use vpr_geo::within_radius;

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data").join(rel)
}

/// A "GPS oracle" ranking: database images ordered by distance to the query (ties by index),
/// the first `k` within `reach`.
fn oracle(ds: &vpr_dataset::Dataset, reach: f64, k: usize) -> Vec<Vec<usize>> {
    let db: Vec<_> = ds.db.iter().map(|i| i.position.unwrap()).collect();
    let q: Vec<_> = ds.queries.iter().map(|i| i.position.unwrap()).collect();
    let near = within_radius(&db, &q, reach).unwrap();
    near.into_iter()
        .zip(&q)
        .map(|(mut c, qp)| {
            // Non-negative f64 bit patterns sort like the numbers.
            c.sort_by_cached_key(|&a| (qp.distance(&db[a]).unwrap().to_bits(), a));
            c.truncate(k);
            c
        })
        .collect()
}

/// Patch-NetVLAD's convention: positives are database images whose UTM coordinates lie within
/// posDistThr = 25 m of the query (sklearn radius_neighbors on utmDb/utmQ).
#[test]
fn pittsburgh_30k_queries_with_a_positive_within_25m() {
    let ds = import(&data("ground-truth-only/PatchNetVLAD_gt/pitts30k_test.npz"), None).unwrap();
    let d = ds.default_threshold.unwrap();
    assert_eq!(d, 25.0, "posDistThr");
    let gt = from_positions(&ds, d).unwrap();
    let with = gt.iter().filter(|p| !p.is_empty()).count();
    let pairs: usize = gt.iter().map(Vec::len).sum();
    println!(
        "STATEMENT pitts30k_test: {with} of {} queries have >= 1 positive within {d} m (UTM 17N, planar); \
         {pairs} positive pairs, {:.1} per query",
        ds.queries.len(),
        pairs as f64 / ds.queries.len() as f64
    );
    assert_eq!(with, 6816);

    // End to end: the GPS oracle must score Recall@1 = 1 at 25 m and have a small top-1 error.
    let ranking = oracle(&ds, 60.0, 50);
    let cfg = EvalConfig { thresholds: vec![10.0, 25.0], ..Default::default() };
    let r = evaluate(&ds, &ranking, &cfg).unwrap();
    println!("{r}");
    assert_eq!(r.per_threshold[1].metrics.recall_at(1), Some(1.0));
    assert!(r.median_top1_error.unwrap() < 10.0);
}

/// Daejeon520: positives from the coordinates (haversine within D) against the author's
/// annotations/D.csv, at every D. Compared at image level (each query panorama's 8 views share
/// one set, so the per-query figures equal the per-panorama ones).
#[test]
fn daejeon520_coordinates_vs_annotations() {
    let ds = import(&data("ground-truth-only/daejeon520"), None).unwrap();
    let Some(Positives::PerThreshold(sets)) = &ds.positives else { panic!("annotations missing") };
    println!("STATEMENT daejeon520 coordinate-derived (haversine, R = 6371008.8 m) vs annotated positives, 500 query panoramas x 8 views:");
    println!("   D | annotated | derived | common | identical sets | mean Jaccard | precision | recall | no-positive q (derived/annot)");
    // Each threshold D, and 1.25 D to check that the annotations stay within that.
    let radii: Vec<f64> = sets.iter().flat_map(|s| [s.threshold, 1.25 * s.threshold]).collect();
    let mut derived_all = from_positions_multi(&ds, &radii).unwrap().into_iter();
    for s in sets {
        let derived = derived_all.next().unwrap();
        let wide = derived_all.next().unwrap();
        let a = agreement(&derived, &s.positives).unwrap();
        let empty_d = derived.iter().filter(|p| p.is_empty()).count() / 8;
        let empty_a = s.positives.iter().filter(|p| p.is_empty()).count() / 8;
        println!(
            "  {:>2} | {:>9} | {:>7} | {:>6} | {:>6.1} % | {:>12.4} | {:>9.4} | {:>6.4} | {empty_d}/{empty_a}",
            s.threshold,
            a.reference_pairs / 64,
            a.derived_pairs / 64,
            a.common_pairs / 64,
            100.0 * a.identical_fraction(),
            a.mean_jaccard,
            a.precision,
            a.recall
        );
        // Lower bounds just under what these files give (see the printed table).
        assert!(a.precision >= 0.97, "D={}: precision {}", s.threshold, a.precision);
        assert!(a.recall >= 0.70, "D={}: recall {}", s.threshold, a.recall);
        assert!(a.mean_jaccard >= 0.70, "D={}: Jaccard {}", s.threshold, a.mean_jaccard);
        // Every annotated positive is within 1.25 D by the coordinates (SOURCE.txt: at most ~1.2 D).
        let covered = agreement(&wide, &s.positives).unwrap();
        assert_eq!(covered.common_pairs, covered.reference_pairs, "D={}", s.threshold);
    }

    // The same GPS-oracle ranking scored against both ground truths.
    let ranking = oracle(&ds, 80.0, 50);
    for truth in [TruthSource::Coordinates, TruthSource::Annotations] {
        let cfg = EvalConfig { truth, metrics: MetricsConfig::default(), ..Default::default() };
        let r = evaluate(&ds, &ranking, &cfg).unwrap();
        println!("GPS-oracle ranking, {truth:?} truth:\n{r}");
        let used = if truth == TruthSource::Coordinates { TruthUsed::Coordinates } else { TruthUsed::Annotations };
        assert!(r.per_threshold.iter().all(|t| t.truth == used));
        if truth == TruthSource::Coordinates {
            assert!(r.per_threshold.iter().all(|t| t.metrics.recall_at(1) == Some(1.0)));
        }
    }
}

/// Frame-tolerance ground truth of the plain sequence layout reproduces the shipped lists.
#[test]
fn sequence_tolerance_matches_shipped_ground_truth() {
    let gardens = import(&data("gardens-point-mini"), Some(Format::Sequence { tolerance: 0 })).unwrap();
    let shipped = import(&data("gardens-point-mini"), None).unwrap();
    let Some(Positives::Fixed(p)) = &shipped.positives else { panic!() };
    assert_eq!(&from_positions(&gardens, 0.0).unwrap(), p);
    assert_eq!(
        gardens.db.iter().map(|i| &i.path).collect::<Vec<_>>(),
        shipped.db.iter().map(|i| &i.path).collect::<Vec<_>>()
    );

    // Corridor: VPR-Bench's pickled list is exactly "within 2 frames".
    let corridor = import(&data("corridor"), Some(Format::Sequence { tolerance: 2 })).unwrap();
    let vb = import(&data("corridor"), None).unwrap();
    let Some(Positives::Fixed(p)) = &vb.positives else { panic!() };
    assert_eq!(&from_positions(&corridor, corridor.default_threshold.unwrap()).unwrap(), p);

    // Nordland thumbnails are every 10th frame: tolerance 0 gives gt.csv's identity.
    let nord = import(&data("nordland-thumbs"), None).unwrap();
    let Some(Positives::Fixed(p)) = &nord.positives else { panic!() };
    assert_eq!(&from_positions(&nord, 0.0).unwrap(), p);
    let wide = from_positions(&nord, 20.0).unwrap();
    assert_eq!(wide[1], vec![0, 1, 2, 3]);
}

/// Manifest round trip on a real import.
#[test]
fn manifest_round_trip_of_a_real_dataset() {
    let ds = import(&data("corridor"), None).unwrap();
    let dir = std::env::temp_dir().join(format!("vpr-eval-manifest-real-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    ds.save_json(&dir.join("manifest.json")).unwrap();
    let back = import(&dir, None).unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(back, ds);
}
