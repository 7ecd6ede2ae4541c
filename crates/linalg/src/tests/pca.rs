use ndarray::{Array1, Array2, Axis};

use super::{normal, rng};
use crate::pca::{Pca, PcaConfig, PcaSolver, WhitenEps};

fn random_matrix(n: usize, d: usize, seed: u64) -> Array2<f32> {
    let mut r = rng(seed);
    // Columns with different scales so the spectrum is well separated.
    Array2::from_shape_fn((n, d), |(_, j)| normal(&mut r) * (1.0 + j as f32 * 0.7))
}

fn with_solver(k: usize, solver: PcaSolver) -> PcaConfig {
    PcaConfig { solver, ..PcaConfig::new(k, false, 0) }
}

/// |cos| between two components (sign is arbitrary).
fn abs_cos(a: ndarray::ArrayView1<f32>, b: ndarray::ArrayView1<f32>) -> f32 {
    (a.dot(&b) / (a.dot(&a).sqrt() * b.dot(&b).sqrt())).abs()
}

fn assert_same_decomposition(a: &Pca, b: &Pca, k: usize) {
    for i in 0..k {
        let (la, lb) = (a.eigenvalues[i], b.eigenvalues[i]);
        assert!((la - lb).abs() <= 1e-4 * la.abs().max(1e-6), "eigenvalue {i}: {la} vs {lb}");
        let c = abs_cos(a.components.row(i), b.components.row(i));
        assert!(c > 1.0 - 1e-4, "component {i}: |cos| = {c}");
    }
}

/// The covariance route (d x d) and the Gram route (n x n) are different
/// computations of the same decomposition; they must agree up to sign, both
/// for a tall (n > d) and a wide (n < d) matrix. On the tall matrix the
/// result is also checked against the definition: eigenvalue i is the
/// variance of the data projected on component i.
#[test]
fn covariance_and_gram_routes_agree() {
    for (n, d) in [(40usize, 12usize), (9, 30)] {
        let x = random_matrix(n, d, n as u64);
        let k = 5;
        let cov = Pca::fit_with(x.view(), &with_solver(k, PcaSolver::Covariance)).expect("cov");
        let gram = Pca::fit_with(x.view(), &with_solver(k, PcaSolver::Gram)).expect("gram");
        assert_same_decomposition(&cov, &gram, k);
        let y = cov.transform(x.view()).expect("transform");
        for i in 0..k {
            let col = y.column(i);
            let var = col.dot(&col) / (n as f32 - 1.0);
            assert!((var - cov.eigenvalues[i]).abs() < 1e-3 * var, "variance {i}: {var} vs {}", cov.eigenvalues[i]);
        }
        // Orthonormal components.
        let g = cov.components.dot(&cov.components.t());
        for i in 0..k {
            for j in 0..k {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((g[[i, j]] - want).abs() < 1e-5);
            }
        }
    }
}

/// Data with two planted orthogonal directions of variance 25 and 9 plus
/// small isotropic noise: PCA finds exactly those directions and variances.
#[test]
fn finds_planted_directions() {
    let (n, d) = (4000, 20);
    let mut r = rng(17);
    let mut u1 = Array1::from_shape_simple_fn(d, || normal(&mut r));
    u1 /= u1.dot(&u1).sqrt();
    let mut u2 = Array1::from_shape_simple_fn(d, || normal(&mut r));
    u2 = &u2 - &(&u1 * u1.dot(&u2));
    u2 /= u2.dot(&u2).sqrt();
    let offset = Array1::from_shape_simple_fn(d, || 3.0 * normal(&mut r));
    let mut x = Array2::<f32>::zeros((n, d));
    for mut row in x.rows_mut() {
        let a = 5.0 * normal(&mut r);
        let b = 3.0 * normal(&mut r);
        let noise = Array1::from_shape_simple_fn(d, || 0.05 * normal(&mut r));
        row.assign(&(&offset + &(&u1 * a) + &(&u2 * b) + &noise));
    }
    let pca = Pca::fit(x.view(), 2, false, 0).expect("fit");
    assert!(abs_cos(pca.components.row(0), u1.view()) > 0.999);
    assert!(abs_cos(pca.components.row(1), u2.view()) > 0.999);
    assert!((pca.eigenvalues[0] - 25.0).abs() < 25.0 * 0.06, "{}", pca.eigenvalues[0]);
    assert!((pca.eigenvalues[1] - 9.0).abs() < 9.0 * 0.06, "{}", pca.eigenvalues[1]);
    let mean_err = (&pca.mean - &offset).mapv(f32::abs).fold(0.0f32, |m, &v| m.max(v));
    assert!(mean_err < 0.25, "mean error {mean_err}");
}

/// The randomised solver agrees with the exact one on the leading
/// components of a matrix with a decaying spectrum, and is deterministic.
#[test]
fn randomized_matches_exact() {
    // Column scales 10 · 0.8^j: a geometrically decaying spectrum.
    let mut r = rng(3);
    let x = Array2::from_shape_fn((300, 80), |(_, j)| normal(&mut r) * 10.0 * 0.8f32.powi(j as i32));
    let k = 6;
    let exact = Pca::fit_with(x.view(), &with_solver(k, PcaSolver::Covariance)).expect("exact");
    let cfg = with_solver(k, PcaSolver::Randomized { oversample: 10, power_iters: 4 });
    let rand_a = Pca::fit_with(x.view(), &cfg).expect("randomized");
    let rand_b = Pca::fit_with(x.view(), &cfg).expect("randomized");
    assert_eq!(rand_a, rand_b);
    for i in 0..k {
        let (la, lb) = (exact.eigenvalues[i], rand_a.eigenvalues[i]);
        assert!((la - lb).abs() <= 1e-3 * la, "eigenvalue {i}: {la} vs {lb}");
        assert!(abs_cos(exact.components.row(i), rand_a.components.row(i)) > 0.999, "component {i}");
    }
}

/// Whitened training data has (close to) identity covariance, the single
/// vector path matches the batch path, and refits are identical.
#[test]
fn whitening_and_determinism() {
    let x = random_matrix(500, 10, 8);
    let pca = Pca::fit(x.view(), 4, true, 0).expect("fit");
    assert_eq!(pca, Pca::fit(x.view(), 4, true, 0).expect("refit"));
    let y = pca.transform(x.view()).expect("transform");
    let mean = y.mean_axis(Axis(0)).expect("rows");
    assert!(mean.iter().all(|m| m.abs() < 1e-4));
    let cov = y.t().dot(&y) / (x.nrows() as f32 - 1.0);
    for i in 0..4 {
        for j in 0..4 {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((cov[[i, j]] - want).abs() < 1e-3, "cov[{i},{j}] = {}", cov[[i, j]]);
        }
    }
    let row = x.row(3).to_vec();
    super::assert_close(&pca.transform_vec(&row).expect("vec"), y.row(3).as_slice().expect("row"), 1e-4, "transform_vec");
    // Default eps is relative to the largest eigenvalue.
    assert!((pca.whiten_eps - 1e-6 * pca.eigenvalues[0]).abs() <= 1e-9 * pca.eigenvalues[0]);
    let abs = Pca::fit_with(x.view(), &PcaConfig { whiten_eps: WhitenEps::Absolute(0.5), ..PcaConfig::new(2, true, 0) })
        .expect("abs eps");
    assert_eq!(abs.whiten_eps, 0.5);
    // Square-root whitening: each coordinate's variance becomes sqrt(eigenvalue + eps).
    let half = Pca::fit_with(x.view(), &PcaConfig { whiten_power: 0.5, ..PcaConfig::new(4, true, 0) }).expect("p = 0.5");
    let yh = half.transform(x.view()).expect("transform");
    for i in 0..4 {
        let var = yh.column(i).iter().map(|v| v * v).sum::<f32>() / (x.nrows() as f32 - 1.0);
        let want = (half.eigenvalues[i] + half.whiten_eps).sqrt();
        assert!((var - want).abs() < 1e-3 * want, "component {i}: variance {var}, want {want}");
    }
}

/// With 3 samples the centred data has rank 2; asking for 3 components in 10-D
/// completes the basis with an orthonormal zero-variance direction.
#[test]
fn gram_route_completes_rank_deficient_basis() {
    let x = random_matrix(3, 10, 4);
    let pca = Pca::fit(x.view(), 3, false, 0).expect("fit");
    assert_eq!(pca.eigenvalues[2], 0.0);
    let g = pca.components.dot(&pca.components.t());
    for i in 0..3 {
        for j in 0..3 {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((g[[i, j]] - want).abs() < 1e-5);
        }
    }
    assert!(Pca::fit(x.view(), 4, false, 0).is_err(), "more components than samples");
    assert!(pca.transform(Array2::<f32>::zeros((1, 9)).view()).is_err(), "wrong width");
}

