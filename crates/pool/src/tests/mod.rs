//! Tests on hand-made inputs with known answers. Kept in one test binary to
//! keep build times low.

mod methods;

use ndarray::Array2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::local::LocalFeatures;

pub(crate) fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Standard normal sample (Box–Muller).
pub(crate) fn normal(r: &mut ChaCha8Rng) -> f32 {
    use rand::Rng;
    let u1: f64 = 1.0 - r.random::<f64>();
    let u2: f64 = r.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// Local features from descriptor rows and pixel positions.
pub(crate) fn features(desc: &[&[f32]], xy: &[(f32, f32)], size: (u32, u32)) -> LocalFeatures {
    let d = desc.first().map_or(0, |r| r.len());
    let desc = Array2::from_shape_fn((desc.len(), d), |(i, j)| desc[i][j]);
    let xy = Array2::from_shape_fn((xy.len(), 2), |(i, j)| if j == 0 { xy[i].0 } else { xy[i].1 });
    let n = desc.nrows();
    LocalFeatures::new(desc, xy, vec![1.0; n], size).expect("valid features")
}

pub(crate) fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: length");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= tol, "{what}[{i}]: {x} vs {y}");
    }
}

pub(crate) fn norm(v: &[f32]) -> f32 {
    v.iter().map(|x| x * x).sum::<f32>().sqrt()
}
