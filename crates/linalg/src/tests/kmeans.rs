use ndarray::{array, Array2};

use super::{normal, rng};
use crate::kmeans::{kmeans_plus_plus, Codebook, IterationReport, KMeansConfig};
use crate::random::sample_rows;

const CENTRES: [[f32; 3]; 4] = [[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, -10.0]];

/// 4 Gaussian blobs (sd 0.5) of 300 points each around `CENTRES`, interleaved.
fn blobs(seed: u64) -> (Array2<f32>, Vec<usize>) {
    let mut r = rng(seed);
    let n_per = 300;
    let mut data = Array2::<f32>::zeros((4 * n_per, 3));
    let mut labels = Vec::new();
    for i in 0..4 * n_per {
        let b = i % 4;
        for j in 0..3 {
            data[[i, j]] = CENTRES[b][j] + 0.5 * normal(&mut r);
        }
        labels.push(b);
    }
    (data, labels)
}

fn dist(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt()
}

/// k-means recovers well-separated planted clusters: every true centre has a
/// centroid within 0.15 of it, and the partition equals the planted one.
#[test]
fn recovers_planted_clusters() {
    let (data, labels) = blobs(7);
    let cfg = KMeansConfig { seed: 3, ..KMeansConfig::default() };
    let (cb, log) = Codebook::train(data.view(), 4, &cfg).expect("train");
    assert_eq!(cb.centroids.dim(), (4, 3));
    let mut word_of_blob = [usize::MAX; 4];
    for (b, c) in CENTRES.iter().enumerate() {
        let (best, d) = (0..4)
            .map(|w| (w, dist(cb.centroids.row(w).as_slice().expect("row"), c)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .expect("4 words");
        assert!(d < 0.15, "centre {b} recovered at distance {d}");
        word_of_blob[b] = best;
    }
    let mut sorted = word_of_blob;
    sorted.sort_unstable();
    assert_eq!(sorted, [0, 1, 2, 3], "one word per blob");
    let words = cb.assign(data.view()).expect("assign");
    for (w, &l) in words.iter().zip(&labels) {
        assert_eq!(*w as usize, word_of_blob[l]);
    }
    // Inertia never increases under Lloyd iterations.
    for pair in log.windows(2) {
        assert!(pair[1] <= pair[0] * (1.0 + 1e-9), "inertia went up: {log:?}");
    }
}

/// The same seed gives bit-identical codebooks and inertia logs.
#[test]
fn deterministic_for_fixed_seed() {
    let (data, _) = blobs(11);
    let cfg = KMeansConfig { seed: 42, init_max_points: 500, ..KMeansConfig::default() };
    let a = Codebook::train(data.view(), 6, &cfg).expect("train a");
    let b = Codebook::train(data.view(), 6, &cfg).expect("train b");
    assert_eq!(a.0, b.0);
    assert_eq!(a.1, b.1);
    let s1 = kmeans_plus_plus(data.view(), 6, 500, 9).expect("init");
    let s2 = kmeans_plus_plus(data.view(), 6, 500, 9).expect("init");
    assert_eq!(s1, s2);
    assert_eq!(sample_rows(data.view(), 10, 5), sample_rows(data.view(), 10, 5));
}

/// Two identical initial centroids leave one word empty after the first
/// assignment (ties go to the lower index); the repair must fire and the
/// final codebook must have no empty word and find all three blobs.
#[test]
fn empty_cluster_repair_triggers() {
    let (data, _) = blobs(5);
    // Keep only blobs 0, 1, 2.
    let rows: Vec<usize> = (0..data.nrows()).filter(|i| i % 4 != 3).collect();
    let data = data.select(ndarray::Axis(0), &rows);
    let init = Codebook::new(array![[10.0, 0.0, 0.0], [10.0, 0.0, 0.0], [-10.0, 0.0, 0.0]]).expect("init");
    let mut reports: Vec<IterationReport> = Vec::new();
    let (cb, _) = Codebook::refine(data.view(), init, &KMeansConfig::default(), |r| reports.push(*r)).expect("refine");
    assert!(reports[0].repaired >= 1, "repair did not trigger: {reports:?}");
    let words = cb.assign(data.view()).expect("assign");
    let mut counts = [0usize; 3];
    for w in words {
        counts[w as usize] += 1;
    }
    assert!(counts.iter().all(|&c| c > 0), "empty cluster left: {counts:?}");
    for c in &CENTRES[..3] {
        let d = (0..3)
            .map(|w| dist(cb.centroids.row(w).as_slice().expect("row"), c))
            .fold(f32::INFINITY, f32::min);
        assert!(d < 0.15, "blob at {c:?} not found (distance {d})");
    }
}

/// Bad shapes and sizes are errors, not panics.
#[test]
fn rejects_bad_input() {
    let (data, _) = blobs(1);
    assert!(Codebook::train(data.view(), 0, &KMeansConfig::default()).is_err());
    assert!(Codebook::train(data.slice(ndarray::s![..3, ..]), 4, &KMeansConfig::default()).is_err());
    let cb = Codebook::new(array![[0.0, 0.0, 0.0]]).expect("cb");
    assert!(cb.assign(array![[1.0, 2.0]].view()).is_err());
    assert!(Codebook::new(array![[f32::NAN]]).is_err());
}

/// Assignment over more rows than one parallel block (8192) agrees with a
/// brute-force nearest-centroid search.
#[test]
fn assign_matches_brute_force() {
    let mut r = rng(2);
    let data = Array2::from_shape_simple_fn((20_000, 5), || normal(&mut r));
    let cents = Array2::from_shape_simple_fn((17, 5), || normal(&mut r));
    let cb = Codebook::new(cents.clone()).expect("cb");
    let (words, d2) = cb.assign_with_distances(data.view()).expect("assign");
    for (i, row) in data.rows().into_iter().enumerate().step_by(97) {
        let dists: Vec<f32> = cents.rows().into_iter().map(|c| (&row - &c).mapv(|v| v * v).sum()).collect();
        let best = dists.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1)).expect("k>0");
        assert!(dists[words[i] as usize] <= *best.1 + 1e-4, "row {i}");
        assert!((d2[i] - best.1).abs() < 1e-3, "row {i} distance");
    }
}

/// The bound-based pruning must not change the result: `refine` follows a
/// naive Lloyd implementation (full search every iteration) step by step on
/// overlapping clusters where many points switch words.
#[test]
fn pruned_lloyd_matches_naive_lloyd() {
    let mut r = rng(31);
    let data = Array2::from_shape_simple_fn((3000, 4), || normal(&mut r));
    let init = kmeans_plus_plus(data.view(), 12, 3000, 1).expect("init");
    let cfg = KMeansConfig { max_iters: 15, tol: 0.0, ..KMeansConfig::default() };
    let (cb, log) = Codebook::refine(data.view(), Codebook::new(init.clone()).expect("cb"), &cfg, |_| {}).expect("refine");

    let mut c = init;
    let mut naive_log = Vec::new();
    for _ in 0..log.len() {
        let mut sums = Array2::<f64>::zeros((12, 4));
        let mut counts = [0usize; 12];
        let mut inertia = 0.0f64;
        for row in data.rows() {
            let (best, d2) = (0..12)
                .map(|j| (j, (&row - &c.row(j)).mapv(|v| v * v).sum()))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .expect("k > 0");
            inertia += f64::from(d2);
            counts[best] += 1;
            sums.row_mut(best).zip_mut_with(&row, |s, &x| *s += f64::from(x));
        }
        for (j, (&count, mut centroid)) in counts.iter().zip(c.rows_mut()).enumerate() {
            assert!(count > 0, "naive reference hit an empty cluster {j}");
            centroid.assign(&(sums.row(j).mapv(|v| (v / count as f64) as f32)));
        }
        naive_log.push(inertia);
    }
    for (a, b) in log.iter().zip(&naive_log) {
        assert!((a - b).abs() < 1e-3 * b, "inertia {a} vs naive {b}");
    }
    let err = (&cb.centroids - &c).mapv(f32::abs).fold(0.0f32, |m, &v| m.max(v));
    assert!(err < 1e-4, "centroids differ from naive Lloyd by {err}");
}


