use ndarray::{array, Array3};

use super::{l2_normalize_rows, select_top_k, LocalFeatures, ScoreSource, SelectConfig};

/// A (C=2, H=2, W=3) map whose activation norms are, row-major,
/// [5, 1, 0 | 2, 13, 3] (3-4-5, 0-1, 0-0, 2-0, 5-12, 3-0 triangles).
fn map() -> Array3<f32> {
    let c0 = array![[3.0f32, 0.0, 0.0], [2.0, 5.0, 3.0]];
    let c1 = array![[4.0f32, 1.0, 0.0], [0.0, 12.0, 0.0]];
    ndarray::stack(ndarray::Axis(0), &[c0.view(), c1.view()]).expect("stack")
}

/// Top-3 by activation norm picks (row 1, col 1), (0, 0), (1, 2) in that
/// order, positions are cell centres times the stride, rows are unit norm.
#[test]
fn selects_top_k_by_activation_norm() {
    let m = map();
    let cfg = SelectConfig { top_k: 3, ..SelectConfig::with_stride(16.0) };
    let f = select_top_k(m.view(), ScoreSource::ActivationNorm, &cfg).expect("select");
    assert_eq!(f.len(), 3);
    assert_eq!(f.score, vec![13.0, 5.0, 3.0]);
    assert_eq!(f.xy, array![[24.0, 24.0], [8.0, 8.0], [40.0, 24.0]]);
    assert_close(f.desc.row(0).as_slice().expect("row"), &[5.0 / 13.0, 12.0 / 13.0], 1e-6, "desc 0");
    assert_close(f.desc.row(1).as_slice().expect("row"), &[0.6, 0.8], 1e-6, "desc 1");
    assert_eq!(f.image_size, (48, 32));
}

/// An external score map overrides the norm; `min_score` drops locations;
/// `normalize = false` keeps raw activations; a mis-sized map is an error.
#[test]
fn external_scores_threshold_and_raw() {
    let m = map();
    let scores = array![[0.1f32, 0.9, 0.5], [0.2, 0.0, 0.7]];
    let cfg = SelectConfig { top_k: 10, min_score: Some(0.5), normalize: false, image_size: Some((50, 30)), ..SelectConfig::with_stride(16.0) };
    let f = select_top_k(m.view(), ScoreSource::Map(scores.view()), &cfg).expect("select");
    assert_eq!(f.score, vec![0.9, 0.7, 0.5]);
    assert_eq!(f.desc, array![[0.0, 1.0], [3.0, 0.0], [0.0, 0.0]]);
    assert_eq!(f.image_size, (50, 30));
    let bad = array![[1.0f32, 2.0]];
    assert!(select_top_k(m.view(), ScoreSource::Map(bad.view()), &cfg).is_err());
}

/// `all_locations` keeps every cell in row-major order.
#[test]
fn all_locations_row_major() {
    let f = LocalFeatures::from_map(map().view(), 8.0, false).expect("all");
    assert_eq!(f.len(), 6);
    assert_eq!(f.xy.row(4).to_vec(), vec![12.0, 12.0]);
    assert_eq!(f.desc.row(4).to_vec(), vec![5.0, 12.0]);
}

/// Zero rows stay zero instead of becoming NaN.
#[test]
fn normalize_rows_handles_zero() {
    let mut x = array![[3.0f32, 4.0], [0.0, 0.0]];
    l2_normalize_rows(&mut x);
    assert_eq!(x, array![[0.6, 0.8], [0.0, 0.0]]);
}

fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
    }
}
