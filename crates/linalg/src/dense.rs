//! Dense linear algebra the pooling code needs and that a pure-Rust build
//! without system BLAS/LAPACK does not otherwise provide.
//!
//! * [`symmetric_eigen`]: eigen-decomposition of a real symmetric matrix by
//!   Householder tridiagonalisation followed by the implicit QL algorithm
//!   (the EISPACK `tred2`/`tql2` pair, as popularised by JAMA). It costs
//!   O(n^3) and is exact to working precision, which is what PCA on 40-D
//!   local descriptors or on a few thousand VLAD vectors needs.
//! * [`par_matmul`] / [`par_matmul_tn`]: matrix products split over rayon
//!   tasks by row blocks. `ndarray`'s `dot` (matrixmultiply) is
//!   single-threaded here, and the reductions are done in a fixed order so
//!   the results do not depend on thread scheduling (PCA and k-means must be
//!   deterministic).
//! * [`orthonormalize_columns`]: an orthonormal basis of a tall matrix's
//!   column space, used by the randomised PCA solver.

use ndarray::{Array1, Array2, ArrayView2, Axis};
use rayon::prelude::*;

use crate::error::{LinalgError, Result};

/// Rows per rayon task in the blocked matrix products.
const ROW_BLOCK: usize = 4096;

/// Eigen-decomposition of a symmetric matrix.
#[derive(Debug, Clone)]
pub struct SymmetricEigen {
    /// Eigenvalues in descending order.
    pub values: Array1<f64>,
    /// Eigenvectors as **rows**, in the same order as `values`; row `i` has
    /// unit length and its largest-magnitude entry is positive (a fixed sign
    /// convention so results are reproducible and comparable).
    pub vectors: Array2<f64>,
}

/// Eigen-decomposition of the symmetric matrix `a` (only its values are
/// read; it is symmetrised as `(a + a^T) / 2` to absorb rounding asymmetry).
///
/// Returns eigenvalues in descending order and the matching unit eigenvectors
/// as rows. Fails on a non-square or non-finite input, or if the QL
/// iteration does not converge (which does not happen for finite symmetric
/// input in practice; the guard exists so a bug cannot hang the caller).
pub fn symmetric_eigen(a: ArrayView2<f64>) -> Result<SymmetricEigen> {
    let n = a.nrows();
    if a.ncols() != n {
        return Err(crate::error::shape_err(
            "symmetric_eigen",
            "a square matrix",
            format!("{}x{}", a.nrows(), a.ncols()),
        ));
    }
    if a.iter().any(|v| !v.is_finite()) {
        return Err(LinalgError::NonFinite("symmetric_eigen input"));
    }
    if n == 0 {
        return Ok(SymmetricEigen {
            values: Array1::zeros(0),
            vectors: Array2::zeros((0, 0)),
        });
    }
    // Row-major n x n working matrix, symmetrised.
    let mut w = vec![0.0f64; n * n];
    for i in 0..n {
        for j in 0..n {
            w[i * n + j] = 0.5 * (a[[i, j]] + a[[j, i]]);
        }
    }
    let mut d = vec![0.0f64; n];
    let mut e = vec![0.0f64; n];
    tred2(&mut w, &mut d, &mut e);
    tql2(&mut w, &mut d, &mut e)?;
    let z = Array2::from_shape_vec((n, n), w)
        .map_err(|err| LinalgError::InvalidArgument(format!("internal: eigenvector matrix: {err}")))?;

    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| d[j].total_cmp(&d[i]).then(i.cmp(&j)));
    let values = Array1::from_iter(order.iter().map(|&i| d[i]));
    let mut vectors = Array2::<f64>::zeros((n, n));
    for (dst, &src) in order.iter().enumerate() {
        let mut row = vectors.row_mut(dst);
        row.assign(&z.row(src));
        fix_sign(row.as_slice_mut().ok_or(LinalgError::InvalidArgument(
            "internal: eigenvector row not contiguous".into(),
        ))?);
    }
    Ok(SymmetricEigen { values, vectors })
}

/// Flips `v` so that its largest-magnitude entry is positive.
pub fn fix_sign<T>(v: &mut [T])
where
    T: Copy + PartialOrd + std::ops::Neg<Output = T> + Default,
{
    let mut best = 0usize;
    let mut best_abs = T::default();
    for (i, &x) in v.iter().enumerate() {
        let ax = if x < T::default() { -x } else { x };
        if ax > best_abs {
            best_abs = ax;
            best = i;
        }
    }
    if v.get(best).is_some_and(|&x| x < T::default()) {
        for x in v.iter_mut() {
            *x = -*x;
        }
    }
}

/// Householder reduction of the symmetric `n x n` matrix in `w` (row-major)
/// to tridiagonal form. On return `d` holds the diagonal, `e[1..]` the
/// sub-diagonal and `w` the accumulated orthogonal transformation **as
/// rows**.
///
/// This is EISPACK/JAMA `tred2` applied to the transposed storage
/// (`V[r][c]` of the textbook version is `w[c * n + r]` here): every inner
/// loop of the textbook version walks down a column, so in this layout they
/// all run along contiguous rows, which matters once `n` exceeds the cache.
fn tred2(w: &mut [f64], d: &mut [f64], e: &mut [f64]) {
    let n = d.len();
    // V[r][c] == w[c * n + r]
    for j in 0..n {
        d[j] = w[j * n + (n - 1)];
    }
    for i in (1..n).rev() {
        let mut scale = 0.0;
        let mut h = 0.0;
        for dk in d.iter().take(i) {
            scale += dk.abs();
        }
        if scale == 0.0 {
            e[i] = d[i - 1];
            for j in 0..i {
                d[j] = w[j * n + (i - 1)];
                w[j * n + i] = 0.0;
                w[i * n + j] = 0.0;
            }
        } else {
            for dk in d.iter_mut().take(i) {
                *dk /= scale;
                h += *dk * *dk;
            }
            let mut f = d[i - 1];
            let mut g = h.sqrt();
            if f > 0.0 {
                g = -g;
            }
            e[i] = scale * g;
            h -= f * g;
            d[i - 1] = f - g;
            for ej in e.iter_mut().take(i) {
                *ej = 0.0;
            }
            for j in 0..i {
                f = d[j];
                w[i * n + j] = f; // V[j][i]
                let row = &w[j * n..j * n + i]; // V[k][j] for k < i
                g = e[j] + row[j] * f;
                for k in (j + 1)..i {
                    g += row[k] * d[k];
                    e[k] += row[k] * f;
                }
                e[j] = g;
            }
            f = 0.0;
            for j in 0..i {
                e[j] /= h;
                f += e[j] * d[j];
            }
            let hh = f / (h + h);
            for j in 0..i {
                e[j] -= hh * d[j];
            }
            for j in 0..i {
                f = d[j];
                g = e[j];
                let row = &mut w[j * n..j * n + i];
                for k in j..i {
                    row[k] -= f * e[k] + g * d[k];
                }
                d[j] = w[j * n + (i - 1)];
                w[j * n + i] = 0.0; // V[i][j]
            }
        }
        d[i] = h;
    }
    for i in 0..n.saturating_sub(1) {
        w[i * n + (n - 1)] = w[i * n + i]; // V[n-1][i] = V[i][i]
        w[i * n + i] = 1.0;
        let h = d[i + 1];
        if h != 0.0 {
            for k in 0..=i {
                d[k] = w[(i + 1) * n + k] / h; // V[k][i+1] / h
            }
            for j in 0..=i {
                // g = Σ_k V[k][i+1] V[k][j] = h Σ_k d[k] V[k][j]
                let row = &mut w[j * n..j * n + i + 1];
                let g: f64 = h * row.iter().zip(d.iter()).map(|(r, dk)| r * dk).sum::<f64>();
                for (r, dk) in row.iter_mut().zip(d.iter()) {
                    *r -= g * dk;
                }
            }
        }
        for k in 0..=i {
            w[(i + 1) * n + k] = 0.0; // V[k][i+1]
        }
    }
    for j in 0..n {
        d[j] = w[j * n + (n - 1)];
        w[j * n + (n - 1)] = 0.0;
    }
    w[(n - 1) * n + (n - 1)] = 1.0;
    e[0] = 0.0;
}

/// Implicit QL iterations on the tridiagonal matrix (`d`, `e`) produced by
/// [`tred2`]. `z` holds the transformation as rows and ends up holding the
/// eigenvectors as rows; `d` the eigenvalues.
fn tql2(z: &mut [f64], d: &mut [f64], e: &mut [f64]) -> Result<()> {
    let n = d.len();
    for i in 1..n {
        e[i - 1] = e[i];
    }
    e[n - 1] = 0.0;
    let mut f = 0.0f64;
    let mut tst1 = 0.0f64;
    let eps = f64::EPSILON;
    const MAX_SWEEPS: usize = 100;
    for l in 0..n {
        tst1 = tst1.max(d[l].abs() + e[l].abs());
        let mut m = l;
        while m < n - 1 && e[m].abs() > eps * tst1 {
            m += 1;
        }
        if m > l {
            let mut sweeps = 0;
            loop {
                sweeps += 1;
                if sweeps > MAX_SWEEPS {
                    return Err(LinalgError::InvalidArgument(format!(
                        "symmetric eigensolver did not converge for eigenvalue {l}"
                    )));
                }
                let mut g = d[l];
                let mut p = (d[l + 1] - g) / (2.0 * e[l]);
                let mut r = p.hypot(1.0);
                if p < 0.0 {
                    r = -r;
                }
                d[l] = e[l] / (p + r);
                d[l + 1] = e[l] * (p + r);
                let dl1 = d[l + 1];
                let mut h = g - d[l];
                for di in d.iter_mut().skip(l + 2) {
                    *di -= h;
                }
                f += h;

                p = d[m];
                let mut c = 1.0;
                let mut c2 = c;
                let mut c3 = c;
                let el1 = e[l + 1];
                let mut s = 0.0;
                let mut s2 = 0.0;
                for i in (l..m).rev() {
                    c3 = c2;
                    c2 = c;
                    s2 = s;
                    g = c * e[i];
                    h = c * p;
                    r = p.hypot(e[i]);
                    e[i + 1] = s * r;
                    s = e[i] / r;
                    c = p / r;
                    p = c * d[i] - s * g;
                    d[i + 1] = h + s * (c * g + s * d[i]);
                    let (lo, hi) = z[i * n..(i + 2) * n].split_at_mut(n);
                    for (zi, zi1) in lo.iter_mut().zip(hi.iter_mut()) {
                        let hv = *zi1;
                        *zi1 = s * *zi + c * hv;
                        *zi = c * *zi - s * hv;
                    }
                }
                p = -s * s2 * c3 * el1 * e[l] / dl1;
                e[l] = s * p;
                d[l] = c * p;
                if e[l].abs() <= eps * tst1 {
                    break;
                }
            }
        }
        d[l] += f;
        e[l] = 0.0;
    }
    Ok(())
}

/// `a · b`, with the rows of `a` split into blocks computed in parallel.
pub fn par_matmul(a: ArrayView2<f32>, b: ArrayView2<f32>) -> Result<Array2<f32>> {
    if a.ncols() != b.nrows() {
        return Err(crate::error::shape_err(
            "par_matmul",
            format!("b with {} rows", a.ncols()),
            format!("{} rows", b.nrows()),
        ));
    }
    let mut out = Array2::<f32>::zeros((a.nrows(), b.ncols()));
    out.axis_chunks_iter_mut(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .zip(a.axis_chunks_iter(Axis(0), ROW_BLOCK).into_par_iter())
        .for_each(|(mut o, ablk)| {
            ndarray::linalg::general_mat_mul(1.0, &ablk, &b, 0.0, &mut o);
        });
    Ok(out)
}

/// `a^T · b` for two tall matrices with the same number of rows. Partial
/// products of row blocks are computed in parallel and summed in block order
/// (deterministic).
pub fn par_matmul_tn(a: ArrayView2<f32>, b: ArrayView2<f32>) -> Result<Array2<f32>> {
    if a.nrows() != b.nrows() {
        return Err(crate::error::shape_err(
            "par_matmul_tn",
            format!("b with {} rows", a.nrows()),
            format!("{} rows", b.nrows()),
        ));
    }
    let partials: Vec<Array2<f32>> = a
        .axis_chunks_iter(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .zip(b.axis_chunks_iter(Axis(0), ROW_BLOCK).into_par_iter())
        .map(|(ablk, bblk)| ablk.t().dot(&bblk))
        .collect();
    let mut out = Array2::<f32>::zeros((a.ncols(), b.ncols()));
    for p in &partials {
        out += p;
    }
    Ok(out)
}

/// `a^T · a` accumulated in f64 over row blocks (parallel, fixed reduction
/// order). Used for covariance and Gram matrices where f32 accumulation over
/// millions of rows would lose digits.
pub fn gram_tn_f64(a: ArrayView2<f32>) -> Array2<f64> {
    let partials: Vec<Array2<f64>> = a
        .axis_chunks_iter(Axis(0), ROW_BLOCK)
        .into_par_iter()
        .map(|blk| {
            let b64 = blk.mapv(f64::from);
            b64.t().dot(&b64)
        })
        .collect();
    let mut out = Array2::<f64>::zeros((a.ncols(), a.ncols()));
    for p in &partials {
        out += p;
    }
    out
}

/// An orthonormal basis (as columns) of the column space of the tall matrix
/// `y`, computed as `Q = Y W Λ^{-1/2}` from the eigen-decomposition
/// `Y^T Y = W Λ W^T` and repeated twice for accuracy (the "CholeskyQR2"
/// idea). Directions whose eigenvalue is below `1e-10` of the largest are
/// dropped, so the result can have fewer columns than `y` when `y` is rank
/// deficient.
pub fn orthonormalize_columns(y: ArrayView2<f32>) -> Result<Array2<f32>> {
    let mut q = y.to_owned();
    for _ in 0..2 {
        let g = gram_tn_f64(q.view());
        let eig = symmetric_eigen(g.view())?;
        let top = eig.values.first().copied().unwrap_or(0.0);
        let keep: Vec<usize> = (0..eig.values.len())
            .filter(|&i| top > 0.0 && eig.values[i] > top * 1e-10)
            .collect();
        let mut w = Array2::<f32>::zeros((q.ncols(), keep.len()));
        for (c, &i) in keep.iter().enumerate() {
            let scale = 1.0 / eig.values[i].sqrt();
            for r in 0..q.ncols() {
                w[[r, c]] = (eig.vectors[[i, r]] * scale) as f32;
            }
        }
        q = par_matmul(q.view(), w.view())?;
    }
    Ok(q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{array, s};

    /// Cyclic Jacobi rotations: a slow but independent reference eigensolver.
    fn jacobi_eigenvalues(a: &Array2<f64>) -> Vec<f64> {
        let n = a.nrows();
        let mut m = a.clone();
        for _ in 0..100 {
            let mut off = 0.0;
            for p in 0..n {
                for q in (p + 1)..n {
                    off += m[[p, q]] * m[[p, q]];
                }
            }
            if off < 1e-26 {
                break;
            }
            for p in 0..n {
                for q in (p + 1)..n {
                    if m[[p, q]].abs() < 1e-300 {
                        continue;
                    }
                    let theta = (m[[q, q]] - m[[p, p]]) / (2.0 * m[[p, q]]);
                    let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                    let t = if theta == 0.0 { 1.0 } else { t };
                    let c = 1.0 / (t * t + 1.0).sqrt();
                    let s = t * c;
                    for k in 0..n {
                        let mkp = m[[k, p]];
                        let mkq = m[[k, q]];
                        m[[k, p]] = c * mkp - s * mkq;
                        m[[k, q]] = s * mkp + c * mkq;
                    }
                    for k in 0..n {
                        let mpk = m[[p, k]];
                        let mqk = m[[q, k]];
                        m[[p, k]] = c * mpk - s * mqk;
                        m[[q, k]] = s * mpk + c * mqk;
                    }
                }
            }
        }
        let mut v: Vec<f64> = (0..n).map(|i| m[[i, i]]).collect();
        v.sort_by(|a, b| b.total_cmp(a));
        v
    }

    fn test_matrix(n: usize) -> Array2<f64> {
        // Deterministic pseudo-random symmetric matrix.
        let mut a = Array2::<f64>::zeros((n, n));
        let mut state = 12345u64;
        for i in 0..n {
            for j in 0..=i {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let v = ((state >> 11) as f64 / (1u64 << 53) as f64) - 0.5;
                a[[i, j]] = v;
                a[[j, i]] = v;
            }
        }
        a
    }

    /// The eigen-decomposition reconstructs the matrix, its vectors are
    /// orthonormal, and its eigenvalues match an independent Jacobi solver.
    #[test]
    fn eigen_matches_jacobi_and_reconstructs() {
        for n in [1usize, 2, 5, 17, 40] {
            let a = test_matrix(n);
            let eig = symmetric_eigen(a.view()).expect("eigen");
            let reference = jacobi_eigenvalues(&a);
            for (x, y) in eig.values.iter().zip(&reference) {
                assert!((x - y).abs() < 1e-9, "n={n}: {x} vs {y}");
            }
            let vt = &eig.vectors;
            let recon = vt.t().dot(&Array2::from_diag(&eig.values)).dot(vt);
            let err = (&recon - &a).mapv(f64::abs).fold(0.0f64, |m, &x| m.max(x));
            assert!(err < 1e-10, "n={n}: reconstruction error {err}");
            let gram = vt.dot(&vt.t());
            let ortho = (&gram - &Array2::<f64>::eye(n)).mapv(f64::abs).fold(0.0f64, |m, &x| m.max(x));
            assert!(ortho < 1e-10, "n={n}: orthogonality error {ortho}");
        }
    }

    /// Eigenvalues of a hand-checkable 2x2 matrix: [[2,1],[1,2]] has 3 and 1
    /// with eigenvectors (1,1)/√2 and (1,-1)/√2 (sign-fixed).
    #[test]
    fn eigen_two_by_two() {
        let a = array![[2.0, 1.0], [1.0, 2.0]];
        let eig = symmetric_eigen(a.view()).expect("eigen");
        assert!((eig.values[0] - 3.0).abs() < 1e-12);
        assert!((eig.values[1] - 1.0).abs() < 1e-12);
        let r = std::f64::consts::FRAC_1_SQRT_2;
        assert!((eig.vectors[[0, 0]] - r).abs() < 1e-12 && (eig.vectors[[0, 1]] - r).abs() < 1e-12);
        assert!((eig.vectors[[1, 0]].abs() - r).abs() < 1e-12);
    }

    #[test]
    fn orthonormalize_gives_orthonormal_columns() {
        let y = test_matrix(30).slice(s![.., ..7]).mapv(|v| v as f32);
        let q = orthonormalize_columns(y.view()).expect("orth");
        assert_eq!(q.ncols(), 7);
        let g = q.t().dot(&q);
        for i in 0..7 {
            for j in 0..7 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((g[[i, j]] - want).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn blocked_products_match_dot() {
        let a = Array2::from_shape_fn((9000, 5), |(i, j)| ((i * 7 + j * 3) % 11) as f32 - 5.0);
        let b = Array2::from_shape_fn((5, 3), |(i, j)| (i as f32) - (j as f32));
        let c = par_matmul(a.view(), b.view()).expect("matmul");
        assert_eq!(c, a.dot(&b));
        let tn = par_matmul_tn(a.view(), a.view()).expect("tn");
        let reference = a.t().dot(&a);
        assert!((&tn - &reference).mapv(f32::abs).sum() < 1e-2);
        assert!(par_matmul(a.view(), a.view()).is_err());
    }
}
