//! The solver core: accuracy, consistency and error tests of every route against an exact f64
//! reference (faer's full symmetric eigendecomposition of the explicit
//! covariance or Gram matrix, computed here in f64 from the data).

use super::solve::{auto_solver, fit, fit_gram_blocks, project, PcaModel, Solver, DENSE_MAX};
use ndarray::{s, Array2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Planted low-rank + noise: `X = 3 + Z diag(s) B + noise * E`, rank `r`,
/// signal scales `s_j = 10 * 0.93^j`, i.i.d. Gaussian `Z`, `B`, `E`.
fn planted(n: usize, d: usize, r: usize, noise: f64, seed: u64) -> Array2<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let b = Array2::from_shape_fn((r, d), |_| normal(&mut rng) / (d as f64).sqrt());
    let z = Array2::from_shape_fn((n, r), |(_, j)| normal(&mut rng) * 10.0 * 0.93f64.powi(j as i32));
    let mut x = z.dot(&b);
    x.mapv_inplace(|v| v + 3.0 + noise * normal(&mut rng) / (d as f64).sqrt());
    x.mapv(|v| v as f32)
}

struct Reference {
    /// All eigenvalues of the covariance that the small side has, decreasing.
    values: Vec<f64>,
    /// Top eigenvectors in input space, as rows (f64).
    vectors: Array2<f64>,
    total: f64,
}

/// Exact PCA in f64: eigendecomposition of the covariance (d <= n) or of the
/// Gram matrix mapped back (d > n).
fn reference(x: &Array2<f32>, k: usize) -> Reference {
    let x64 = x.mapv(f64::from);
    let (n, d) = x64.dim();
    let mean = x64.mean_axis(ndarray::Axis(0)).unwrap();
    let xc = &x64 - &mean;
    let denom = (n - 1) as f64;
    let small = if d <= n { xc.t().dot(&xc) / denom } else { xc.dot(&xc.t()) / denom };
    let m = small.nrows();
    let a = faer::Mat::<f64>::from_fn(m, m, |i, j| small[[i, j]]);
    let e = a.as_ref().self_adjoint_eigen(faer::Side::Lower).unwrap();
    let vals: Vec<f64> = (0..m).map(|j| e.S().column_vector()[m - 1 - j]).collect();
    let mut vecs = Array2::<f64>::zeros((k, d));
    for j in 0..k {
        let col: Vec<f64> = (0..m).map(|i| e.U()[(i, m - 1 - j)]).collect();
        if d <= n {
            for i in 0..d {
                vecs[[j, i]] = col[i];
            }
        } else {
            let v = ndarray::Array1::from(col);
            let u = xc.t().dot(&v);
            let nrm = u.dot(&u).sqrt();
            vecs.row_mut(j).assign(&(u / nrm));
        }
    }
    let total = xc.iter().map(|v| v * v).sum::<f64>() / denom;
    Reference { values: vals, vectors: vecs, total }
}

fn max_rel_eig_err(model: &PcaModel, r: &Reference) -> f64 {
    model
        .eigenvalues
        .iter()
        .zip(&r.values)
        .map(|(&a, &b)| ((f64::from(a) - b) / b).abs())
        .fold(0.0, f64::max)
}

/// Smallest cosine of the principal angles between the component subspace
/// and the reference one (1 = same subspace).
fn min_principal_cos(model: &PcaModel, r: &Reference) -> f64 {
    let k = model.components.nrows();
    let u = model.components.mapv(f64::from);
    let m = u.dot(&r.vectors.slice(s![..k, ..]).t()); // k x k
    let a = faer::Mat::<f64>::from_fn(k, k, |i, j| m[[i, j]]);
    let sv = a.as_ref().singular_values().unwrap();
    sv.iter().cloned().fold(f64::INFINITY, f64::min)
}

fn check_orthonormal(model: &PcaModel, tol: f64) {
    let u = model.components.mapv(f64::from);
    let g = u.dot(&u.t());
    for i in 0..g.nrows() {
        for j in 0..g.ncols() {
            let want = if i == j { 1.0 } else { 0.0 };
            assert!((g[[i, j]] - want).abs() < tol, "U U^T[{i},{j}] = {}", g[[i, j]]);
        }
        // sign convention: largest-|.| entry positive
        let row = model.components.row(i);
        let best = row.iter().cloned().fold(0.0f32, |a, b| if b.abs() > a.abs() { b } else { a });
        assert!(best > 0.0, "row {i} sign convention");
    }
    for w in model.eigenvalues.windows(2) {
        assert!(w[0] >= w[1], "eigenvalues not decreasing: {w:?}");
    }
}

fn check_against(model: &PcaModel, r: &Reference, eig_tol: f64, name: &str) {
    let err = max_rel_eig_err(model, r);
    assert!(err < eig_tol, "{name}: max relative eigenvalue error {err:e}");
    let cos = min_principal_cos(model, r);
    assert!(cos > 1.0 - 1e-4, "{name}: subspace min cosine {cos}");
    assert!((model.total_variance - r.total).abs() < 1e-6 * r.total, "{name}: total variance {} vs {}", model.total_variance, r.total);
    let evr_ref = r.values[..model.components.nrows()].iter().sum::<f64>() / r.total;
    assert!((model.explained_variance_ratio() - evr_ref).abs() < 1e-4, "{name}: evr {} vs {evr_ref}", model.explained_variance_ratio());
    check_orthonormal(model, 1e-4);
}

#[test]
fn covariance_route_dense_matches_reference() {
    let x = planted(500, 120, 12, 0.3, 1);
    let r = reference(&x, 12);
    let m = fit(x.view(), 12, Solver::Covariance, 0).unwrap();
    check_against(&m, &r, 1e-4, "covariance");
}

#[test]
fn gram_route_dense_matches_reference() {
    let x = planted(150, 700, 12, 0.3, 2);
    let r = reference(&x, 12);
    let m = fit(x.view(), 12, Solver::Gram, 0).unwrap();
    check_against(&m, &r, 1e-4, "gram");
}

/// Large enough (n = 1600 > DENSE_MAX) for the Gram eigenproblem to go through
/// the Chebyshev-filtered subspace iteration.
#[test]
fn gram_route_iterative_matches_reference() {
    let x = planted(1600, 1700, 40, 0.3, 3);
    assert!(1600 > DENSE_MAX);
    let r = reference(&x, 40);
    let m = fit(x.view(), 40, Solver::Gram, 0).unwrap();
    check_against(&m, &r, 1e-4, "gram/iterative");
}

/// A flat, full-rank power-law spectrum like VLAD's (variance `(1 + j)^-0.5`): the
/// directions near the k-th carry almost the same variance, so the iterative solver stops on
/// the explained-variance rule rather than on every residual. The captured variance must
/// still match the exact one to 2e-4 of the total, the leading eigenvalues to 1e-4.
#[test]
fn gram_route_iterative_flat_spectrum() {
    let (n, d, k) = (1700, 1800, 400);
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let b = Array2::from_shape_fn((d, d), |_| normal(&mut rng) / (d as f64).sqrt());
    let z = Array2::from_shape_fn((n, d), |(_, j)| normal(&mut rng) * (1.0 + j as f64).powf(-0.25));
    let x = z.dot(&b).mapv(|v| v as f32);
    let r = reference(&x, k);
    let m = fit(x.view(), k, Solver::Gram, 0).unwrap();
    let evr_ref = r.values[..k].iter().sum::<f64>() / r.total;
    let evr = m.explained_variance_ratio();
    assert!(evr <= evr_ref + 1e-5 && evr > evr_ref - 2e-4, "evr {evr} vs exact {evr_ref}");
    for j in 0..10 {
        let (a, b) = (f64::from(m.eigenvalues[j]), r.values[j]);
        assert!(((a - b) / b).abs() < 1e-4, "eigenvalue {j}: {a} vs {b}");
    }
    check_orthonormal(&m, 1e-4);
    // The variance along the returned components is what was reported.
    let y = project(&m.mean, &m.components, x.view());
    let captured: f64 = y.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>() / (n - 1) as f64;
    assert!((captured / r.total - evr).abs() < 1e-4, "captured {} vs reported {evr}", captured / r.total);
}

/// Components whose Gram eigenvalues are ~1e-7 of the largest (a strong low-rank signal over
/// faint noise) are still mapped back from the Gram side and come out orthonormal.
#[test]
fn gram_route_maps_back_faint_directions() {
    let x = planted(1600, 1700, 20, 0.002, 22);
    let k = 60;
    let r = reference(&x, k);
    let m = fit(x.view(), k, Solver::Gram, 0).unwrap();
    assert!(r.values[k - 1] < 1e-5 * r.values[0], "the test needs faint directions: {:e}", r.values[k - 1] / r.values[0]);
    check_orthonormal(&m, 1e-4);
    let evr_ref = r.values[..k].iter().sum::<f64>() / r.total;
    assert!((m.explained_variance_ratio() - evr_ref).abs() < 1e-5, "evr {} vs {evr_ref}", m.explained_variance_ratio());
    for j in 0..20 {
        let (a, b) = (f64::from(m.eigenvalues[j]), r.values[j]);
        assert!(((a - b) / b).abs() < 1e-4, "eigenvalue {j}: {a} vs {b}");
    }
}

#[test]
fn covariance_route_iterative_matches_reference() {
    let x = planted(1800, 1600, 30, 0.3, 4);
    let r = reference(&x, 30);
    let m = fit(x.view(), 30, Solver::Covariance, 0).unwrap();
    check_against(&m, &r, 1e-4, "covariance/iterative");
}

#[test]
fn randomized_route_matches_reference() {
    let x = planted(600, 500, 15, 0.3, 5);
    let r = reference(&x, 15);
    let m = fit(x.view(), 15, Solver::Randomized { oversample: 10, power_iters: 4 }, 7).unwrap();
    check_against(&m, &r, 1e-4, "randomized");
}

/// All routes (and Auto) agree with each other on the explained variance.
#[test]
fn routes_agree_on_explained_variance() {
    let x = planted(400, 300, 20, 1.0, 6);
    let k = 16;
    let r = reference(&x, k);
    let evr_ref = r.values[..k].iter().sum::<f64>() / r.total;
    let solvers = [
        Solver::Auto,
        Solver::Covariance,
        Solver::Gram,
        Solver::Randomized { oversample: 10, power_iters: 4 },
    ];
    for s in solvers {
        let m = fit(x.view(), k, s, 3).unwrap();
        let evr = m.explained_variance_ratio();
        assert!((evr - evr_ref).abs() < 1e-3, "{s:?}: evr {evr} vs {evr_ref}");
        check_orthonormal(&m, 1e-4);
    }
}

#[test]
fn deterministic_for_a_seed() {
    let x = planted(300, 250, 10, 0.5, 8);
    for s in [Solver::Randomized { oversample: 5, power_iters: 2 }, Solver::Gram, Solver::Covariance] {
        let a = fit(x.view(), 8, s, 11).unwrap();
        let b = fit(x.view(), 8, s, 11).unwrap();
        assert_eq!(a, b, "{s:?} not deterministic");
    }
    // the iterative eigensolver too
    let x = planted(1600, 1650, 20, 0.5, 9);
    let a = fit(x.view(), 20, Solver::Gram, 5).unwrap();
    let b = fit(x.view(), 20, Solver::Gram, 5).unwrap();
    assert_eq!(a, b, "iterative Gram not deterministic");
}

#[test]
fn fit_gram_blocks_equals_fit_gram() {
    let x = planted(200, 5000, 10, 0.3, 10);
    let (n, d) = x.dim();
    let a = fit(x.view(), 10, Solver::Gram, 1).unwrap();
    let mut calls = 0;
    let b = fit_gram_blocks(
        n,
        d,
        10,
        |c0, c1, buf| {
            calls += 1;
            let w = c1 - c0;
            for i in 0..n {
                for j in c0..c1 {
                    buf[i * w + j - c0] = x[[i, j]];
                }
            }
        },
        1,
    )
    .unwrap();
    assert!(calls >= 2);
    assert_eq!(a, b);
    // and agrees with the reference
    let r = reference(&x, 10);
    check_against(&b, &r, 1e-4, "fit_gram_blocks");
}

#[test]
fn rank_deficient_completes_components() {
    // 6 samples in 30-D: centred rank <= 5, ask for all 6 directions.
    let x = planted(6, 30, 3, 0.5, 12);
    for s in [Solver::Gram, Solver::Covariance, Solver::Randomized { oversample: 0, power_iters: 1 }] {
        let m = fit(x.view(), 6, s, 0).unwrap();
        check_orthonormal(&m, 1e-4);
        assert!(m.eigenvalues[5].abs() < 1e-5 * m.eigenvalues[0], "{s:?}: {:?}", m.eigenvalues);
        assert!((m.explained_variance_ratio() - 1.0).abs() < 1e-4);
    }
}

#[test]
fn transform_projects_and_whitens() {
    let x = planted(500, 80, 10, 0.3, 13);
    let m = fit(x.view(), 10, Solver::Auto, 0).unwrap();
    let y = project(&m.mean, &m.components, x.view());
    let mut yw = y.clone();
    for (j, mut c) in yw.columns_mut().into_iter().enumerate() {
        c.mapv_inplace(|v| v / m.eigenvalues[j].sqrt());
    }
    let n = x.nrows() as f64;
    for j in 0..10 {
        let col = y.column(j);
        let mean = col.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = col.iter().map(|&v| (f64::from(v) - mean).powi(2)).sum::<f64>() / (n - 1.0);
        assert!(mean.abs() < 1e-3 * var.sqrt(), "component {j} not centred");
        assert!((var - f64::from(m.eigenvalues[j])).abs() < 1e-4 * var, "component {j}: var {var} vs {}", m.eigenvalues[j]);
        let colw = yw.column(j);
        let varw = colw.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / (n - 1.0);
        assert!((varw - 1.0).abs() < 1e-3, "whitened variance {varw}");
    }
    // compare with a plain f64 projection
    let u = m.components.mapv(f64::from);
    let mean = ndarray::Array1::from(m.mean.iter().map(|&v| f64::from(v)).collect::<Vec<_>>());
    let xc = x.mapv(f64::from) - &mean;
    let yr = xc.dot(&u.t());
    let err = (&yr - &y.mapv(f64::from)).mapv(f64::abs).fold(0.0f64, |a, &b| a.max(b));
    assert!(err < 1e-4, "transform error {err}");
}

#[test]
fn errors_on_bad_input() {
    let x = planted(20, 10, 3, 0.1, 14);
    assert!(fit(x.view(), 11, Solver::Auto, 0).is_err(), "k > min(n, d)");
    assert!(fit(x.view(), 0, Solver::Auto, 0).is_err(), "k = 0");
    let y = planted(8, 30, 3, 0.1, 14);
    assert!(fit(y.view(), 9, Solver::Gram, 0).is_err(), "k > n");
    let mut bad = x.clone();
    bad[[3, 4]] = f32::NAN;
    for s in [Solver::Auto, Solver::Covariance, Solver::Gram, Solver::Randomized { oversample: 2, power_iters: 1 }] {
        assert!(fit(bad.view(), 3, s, 0).is_err(), "{s:?} accepted NaN");
    }
    bad[[3, 4]] = f32::INFINITY;
    assert!(fit(bad.view(), 3, Solver::Auto, 0).is_err(), "accepted inf");
    assert!(fit_gram_blocks(20, 10, 11, |_, _, _| {}, 0).is_err());
    let r = fit_gram_blocks(20, 10, 3, |_, _, buf| buf.iter_mut().for_each(|v| *v = f32::NAN), 0);
    assert!(r.is_err(), "fit_gram_blocks accepted NaN");
}

#[test]
fn auto_rule_shapes() {
    // tall and narrow -> covariance; short and wide -> Gram; k small -> randomized
    assert_eq!(auto_solver(100_000, 256, 64), Solver::Covariance);
    assert_eq!(auto_solver(500, 50_000, 256), Solver::Gram);
    assert!(matches!(auto_solver(20_000, 20_000, 64), Solver::Randomized { .. }));
}
