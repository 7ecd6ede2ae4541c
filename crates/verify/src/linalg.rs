//! The small dense linear algebra the solvers need, in f64: 3x3 matrices, the symmetric
//! eigendecomposition (cyclic Jacobi) of the 9x9 normal matrices of DLT / 8-point systems, a
//! null space by Gaussian elimination with full pivoting, and a cubic's real roots.

/// A 3x3 matrix, row-major: `m.0[row][col]`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Mat3(pub [[f64; 3]; 3]);

impl Mat3 {
    pub const IDENTITY: Mat3 = Mat3([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);

    /// From 9 values in row-major order.
    pub fn from_row_slice(v: &[f64]) -> Mat3 {
        assert!(v.len() >= 9, "Mat3::from_row_slice needs 9 values");
        Mat3([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]])
    }

    /// The 9 values in row-major order.
    pub fn to_row_array(&self) -> [f64; 9] {
        let m = &self.0;
        [m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2]]
    }

    pub fn mul(&self, b: &Mat3) -> Mat3 {
        let (a, b) = (&self.0, &b.0);
        let mut r = [[0.0; 3]; 3];
        for (i, ri) in r.iter_mut().enumerate() {
            for (j, rij) in ri.iter_mut().enumerate() {
                *rij = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
            }
        }
        Mat3(r)
    }

    pub fn transpose(&self) -> Mat3 {
        let m = &self.0;
        Mat3([[m[0][0], m[1][0], m[2][0]], [m[0][1], m[1][1], m[2][1]], [m[0][2], m[1][2], m[2][2]]])
    }

    pub fn mul_vec(&self, v: [f64; 3]) -> [f64; 3] {
        let m = &self.0;
        [
            m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
            m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
        ]
    }

    pub fn det(&self) -> f64 {
        let m = &self.0;
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    }

    /// Adjugate (transpose of the cofactor matrix): `adj(m) * m = det(m) * I`.
    pub fn adjugate(&self) -> Mat3 {
        let m = &self.0;
        Mat3([
            [
                m[1][1] * m[2][2] - m[1][2] * m[2][1],
                m[0][2] * m[2][1] - m[0][1] * m[2][2],
                m[0][1] * m[1][2] - m[0][2] * m[1][1],
            ],
            [
                m[1][2] * m[2][0] - m[1][0] * m[2][2],
                m[0][0] * m[2][2] - m[0][2] * m[2][0],
                m[0][2] * m[1][0] - m[0][0] * m[1][2],
            ],
            [
                m[1][0] * m[2][1] - m[1][1] * m[2][0],
                m[0][1] * m[2][0] - m[0][0] * m[2][1],
                m[0][0] * m[1][1] - m[0][1] * m[1][0],
            ],
        ])
    }

    /// Inverse, or None when the matrix is singular relative to its scale.
    pub fn inverse(&self) -> Option<Mat3> {
        let d = self.det();
        let n = self.frobenius();
        if !d.is_finite() || n == 0.0 || d.abs() <= 1e-14 * n * n * n {
            return None;
        }
        Some(self.adjugate().scale(1.0 / d))
    }

    pub fn scale(&self, s: f64) -> Mat3 {
        let mut r = self.0;
        r.iter_mut().flatten().for_each(|v| *v *= s);
        Mat3(r)
    }

    pub fn frobenius(&self) -> f64 {
        self.0.iter().flatten().map(|v| v * v).sum::<f64>().sqrt()
    }

    pub fn is_finite(&self) -> bool {
        self.0.iter().flatten().all(|v| v.is_finite())
    }

    /// Scaled to unit Frobenius norm with the sign that makes the largest-magnitude entry
    /// positive: a canonical representative of the projective class (for comparisons).
    pub fn normalized(&self) -> Mat3 {
        let n = self.frobenius();
        if n == 0.0 {
            return *self;
        }
        let big = self.0.iter().flatten().copied().fold(0.0f64, |a, v| if v.abs() > a.abs() { v } else { a });
        self.scale(big.signum() / n)
    }

    /// Scaled so that entry (2, 2) is 1 (the usual homography convention), when it is not ~0.
    pub fn normalized_h33(&self) -> Mat3 {
        let h = self.0[2][2];
        if h.abs() > 1e-12 * self.frobenius() {
            self.scale(1.0 / h)
        } else {
            self.normalized()
        }
    }
}

/// Distance between two projective 3x3 matrices: Frobenius norm of the difference of their
/// canonical unit-norm representatives (0 = the same up to scale, at most 2).
pub fn projective_distance(a: &Mat3, b: &Mat3) -> f64 {
    let (a, b) = (a.normalized(), b.normalized());
    let d: f64 = a.0.iter().flatten().zip(b.0.iter().flatten()).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt();
    let s: f64 = a.0.iter().flatten().zip(b.0.iter().flatten()).map(|(x, y)| (x + y) * (x + y)).sum::<f64>().sqrt();
    d.min(s)
}

/// Eigendecomposition of a symmetric N x N matrix by cyclic Jacobi rotations.
/// Returns eigenvalues ascending and the matching eigenvectors as rows (`vecs[k]` is the k-th).
pub fn sym_eigen<const N: usize>(a: &[[f64; N]; N]) -> ([f64; N], [[f64; N]; N]) {
    let mut a = *a;
    // v holds eigenvectors as columns during the iteration.
    let mut v = [[0.0; N]; N];
    for (i, r) in v.iter_mut().enumerate() {
        r[i] = 1.0;
    }
    let scale: f64 = a.iter().flatten().map(|x| x * x).sum::<f64>().sqrt();
    if scale > 0.0 && scale.is_finite() {
        for _sweep in 0..60 {
            let off: f64 = (0..N).flat_map(|i| (0..N).filter(move |&j| j != i).map(move |j| (i, j))).map(|(i, j)| a[i][j] * a[i][j]).sum();
            if off.sqrt() <= 1e-15 * scale {
                break;
            }
            for p in 0..N {
                for q in p + 1..N {
                    let apq = a[p][q];
                    if apq.abs() <= 1e-300 {
                        continue;
                    }
                    let theta = (a[q][q] - a[p][p]) / (2.0 * apq);
                    let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                    let t = if theta == 0.0 { 1.0 } else { t };
                    let c = 1.0 / (t * t + 1.0).sqrt();
                    let s = t * c;
                    // A <- J^T A J on rows/columns p, q.
                    for k in 0..N {
                        let (akp, akq) = (a[k][p], a[k][q]);
                        a[k][p] = c * akp - s * akq;
                        a[k][q] = s * akp + c * akq;
                    }
                    for k in 0..N {
                        let (apk, aqk) = (a[p][k], a[q][k]);
                        a[p][k] = c * apk - s * aqk;
                        a[q][k] = s * apk + c * aqk;
                    }
                    for row in v.iter_mut() {
                        let (vp, vq) = (row[p], row[q]);
                        row[p] = c * vp - s * vq;
                        row[q] = s * vp + c * vq;
                    }
                }
            }
        }
    }
    let mut order: [usize; N] = [0; N];
    for (i, o) in order.iter_mut().enumerate() {
        *o = i;
    }
    order.sort_by(|&i, &j| a[i][i].total_cmp(&a[j][j]));
    let mut vals = [0.0; N];
    let mut vecs = [[0.0; N]; N];
    for (k, &i) in order.iter().enumerate() {
        vals[k] = a[i][i];
        for r in 0..N {
            vecs[k][r] = v[r][i];
        }
    }
    (vals, vecs)
}

/// Eigenvector of the smallest eigenvalue of a symmetric positive semi-definite 9 x 9 matrix by
/// inverse iteration from `start` (warm start: the previous model in an IRLS loop), with a
/// Cholesky factorisation of `m + delta I` (delta = 1e-13 trace, so a singular `m` still
/// factors and its null vector is found in one step). About 30x cheaper than [`sym_eigen`].
/// None when the factorisation fails or the iteration does not converge (then use `sym_eigen`).
pub fn smallest_eigvec_psd9(m: &[[f64; 9]; 9], start: &[f64; 9]) -> Option<[f64; 9]> {
    const N: usize = 9;
    let tr: f64 = (0..N).map(|i| m[i][i]).sum();
    if !(tr > 0.0 && tr.is_finite()) {
        return None;
    }
    let delta = 1e-13 * tr;
    let mut l = [[0.0f64; N]; N];
    for j in 0..N {
        let mut d = m[j][j] + delta;
        for k in 0..j {
            d -= l[j][k] * l[j][k];
        }
        if !(d > 0.0) {
            return None;
        }
        let dj = d.sqrt();
        l[j][j] = dj;
        let inv = 1.0 / dj;
        for i in j + 1..N {
            let mut v = m[i][j];
            for k in 0..j {
                v -= l[i][k] * l[j][k];
            }
            l[i][j] = v * inv;
        }
    }
    let norm = |v: &[f64; N]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let n0 = norm(start);
    if !(n0 > 0.0 && n0.is_finite()) {
        return None;
    }
    let mut x = start.map(|v| v / n0);
    for _ in 0..40 {
        // Solve L L^T y = x.
        let mut y = [0.0f64; N];
        for i in 0..N {
            let mut v = x[i];
            for k in 0..i {
                v -= l[i][k] * y[k];
            }
            y[i] = v / l[i][i];
        }
        for i in (0..N).rev() {
            let mut v = y[i];
            for k in i + 1..N {
                v -= l[k][i] * y[k];
            }
            y[i] = v / l[i][i];
        }
        let ny = norm(&y);
        if !(ny > 0.0 && ny.is_finite()) {
            return None;
        }
        y.iter_mut().for_each(|v| *v /= ny);
        let diff: f64 = y.iter().zip(&x).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
        x = y;
        if diff < 1e-11 {
            return Some(x);
        }
    }
    None
}

/// Basis of the null space of an R x C matrix (R < C) by Gaussian elimination with full
/// pivoting. Returns None when the rank is below R (the system is degenerate). The basis has
/// C - R vectors, each of unit norm.
pub fn null_space<const R: usize, const C: usize>(a: &[[f64; C]; R]) -> Option<Vec<[f64; C]>> {
    let mut m = *a;
    let mut col_of: [usize; C] = [0; C];
    for (i, c) in col_of.iter_mut().enumerate() {
        *c = i;
    }
    let scale = m.iter().flatten().fold(0.0f64, |s, v| s.max(v.abs()));
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let tol = 1e-10 * scale;
    for r in 0..R {
        // Full pivot in the remaining submatrix.
        let (mut pr, mut pc, mut best) = (r, r, 0.0);
        for (i, row) in m.iter().enumerate().skip(r) {
            for (j, v) in row.iter().enumerate().skip(r) {
                if v.abs() > best {
                    best = v.abs();
                    pr = i;
                    pc = j;
                }
            }
        }
        if best <= tol {
            return None;
        }
        m.swap(r, pr);
        if pc != r {
            for row in m.iter_mut() {
                row.swap(r, pc);
            }
            col_of.swap(r, pc);
        }
        let inv = 1.0 / m[r][r];
        for j in r..C {
            m[r][j] *= inv;
        }
        for i in 0..R {
            if i != r {
                let f = m[i][r];
                if f != 0.0 {
                    for j in r..C {
                        m[i][j] -= f * m[r][j];
                    }
                }
            }
        }
    }
    // Now m = [I | B] in permuted columns: x_pivot = -B x_free.
    let mut basis = Vec::with_capacity(C - R);
    for f in R..C {
        let mut x = [0.0; C];
        x[col_of[f]] = 1.0;
        for (i, row) in m.iter().enumerate() {
            x[col_of[i]] = -row[f];
        }
        let n = x.iter().map(|v| v * v).sum::<f64>().sqrt();
        x.iter_mut().for_each(|v| *v /= n);
        basis.push(x);
    }
    Some(basis)
}

/// Real roots of `c3 x^3 + c2 x^2 + c1 x + c0`, each polished by Newton steps. Falls back to the
/// quadratic / linear case when the leading coefficients vanish relative to the others.
pub fn cubic_real_roots(c3: f64, c2: f64, c1: f64, c0: f64) -> Vec<f64> {
    let big = c3.abs().max(c2.abs()).max(c1.abs()).max(c0.abs());
    if big == 0.0 || !big.is_finite() {
        return vec![];
    }
    let mut roots = Vec::with_capacity(3);
    if c3.abs() <= 1e-12 * big {
        // Quadratic.
        if c2.abs() <= 1e-12 * big {
            if c1.abs() > 1e-12 * big {
                roots.push(-c0 / c1);
            }
        } else {
            let disc = c1 * c1 - 4.0 * c2 * c0;
            if disc >= 0.0 {
                let q = -0.5 * (c1 + c1.signum() * disc.sqrt());
                if q != 0.0 {
                    roots.push(q / c2);
                    roots.push(c0 / q);
                } else {
                    roots.push(0.0);
                }
            }
        }
    } else {
        // Depressed cubic t^3 + p t + q with x = t - a/3.
        let (a, b, c) = (c2 / c3, c1 / c3, c0 / c3);
        let p = b - a * a / 3.0;
        let q = 2.0 * a * a * a / 27.0 - a * b / 3.0 + c;
        let shift = -a / 3.0;
        let disc = (q / 2.0) * (q / 2.0) + (p / 3.0) * (p / 3.0) * (p / 3.0);
        if disc > 0.0 {
            let sd = disc.sqrt();
            let u = (-q / 2.0 + sd).cbrt();
            let v = (-q / 2.0 - sd).cbrt();
            roots.push(u + v + shift);
        } else if p == 0.0 {
            roots.push(shift);
        } else {
            // Three real roots (trigonometric form).
            let r = (-p / 3.0).sqrt();
            let arg = (-q / (2.0 * r * r * r)).clamp(-1.0, 1.0);
            let phi = arg.acos();
            for k in 0..3 {
                roots.push(2.0 * r * ((phi - 2.0 * std::f64::consts::PI * k as f64) / 3.0).cos() + shift);
            }
        }
    }
    // Newton polish on the original polynomial.
    for x in roots.iter_mut() {
        for _ in 0..3 {
            let f = ((c3 * *x + c2) * *x + c1) * *x + c0;
            let df = (3.0 * c3 * *x + 2.0 * c2) * *x + c1;
            if df == 0.0 {
                break;
            }
            let step = f / df;
            if !step.is_finite() {
                break;
            }
            *x -= step;
        }
    }
    roots.retain(|x| x.is_finite());
    roots
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobi_eigen_reconstructs() {
        let b = [[2.0, 1.0, 0.5], [1.0, 3.0, -0.2], [0.5, -0.2, 1.0]];
        let (vals, vecs) = sym_eigen(&b);
        for k in 0..3 {
            for i in 0..3 {
                let av: f64 = (0..3).map(|j| b[i][j] * vecs[k][j]).sum();
                assert!((av - vals[k] * vecs[k][i]).abs() < 1e-12);
            }
        }
        assert!(vals[0] <= vals[1] && vals[1] <= vals[2]);
    }

    #[test]
    fn inverse_iteration_finds_the_smallest_eigenvector() {
        // A = Q diag(0.001, 1..8) Q^T for a Q from Jacobi on some symmetric matrix.
        let mut b = [[0.0; 9]; 9];
        for i in 0..9 {
            for j in 0..9 {
                b[i][j] = ((i * 7 + j * 3) as f64).sin() + ((j * 7 + i * 3) as f64).sin();
            }
        }
        let (_, q) = sym_eigen(&b);
        let lam = [1e-3, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
        let mut a = [[0.0; 9]; 9];
        for i in 0..9 {
            for j in 0..9 {
                a[i][j] = (0..9).map(|k| lam[k] * q[k][i] * q[k][j]).sum();
            }
        }
        let v = smallest_eigvec_psd9(&a, &[1.0; 9]).unwrap();
        let dot: f64 = v.iter().zip(&q[0]).map(|(x, y)| x * y).sum();
        assert!((dot.abs() - 1.0).abs() < 1e-12, "{dot}");
    }

    #[test]
    fn null_space_of_rank_deficient() {
        let a = [[1.0, 2.0, 3.0], [2.0, 4.0, 6.5]];
        let ns = null_space(&a).unwrap();
        assert_eq!(ns.len(), 1);
        for row in &a {
            let d: f64 = row.iter().zip(&ns[0]).map(|(x, y)| x * y).sum();
            assert!(d.abs() < 1e-12);
        }
        assert!(null_space(&[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]).is_none());
    }

    #[test]
    fn cubic_roots() {
        // (x-1)(x-2)(x+3) = x^3 - 7x + 6
        let mut r = cubic_real_roots(1.0, 0.0, -7.0, 6.0);
        r.sort_by(f64::total_cmp);
        assert_eq!(r.len(), 3);
        for (a, b) in r.iter().zip([-3.0, 1.0, 2.0]) {
            assert!((a - b).abs() < 1e-12);
        }
        let r = cubic_real_roots(2.0, 0.0, 2.0, -4.0); // 2(x^3 + x - 2) = 2(x-1)(x^2+x+2)
        assert_eq!(r.len(), 1);
        assert!((r[0] - 1.0).abs() < 1e-12);
        let r = cubic_real_roots(0.0, 1.0, -3.0, 2.0);
        assert_eq!(r.len(), 2);
    }

    #[test]
    fn inverse_and_det() {
        let m = Mat3([[2.0, 0.5, 1.0], [0.1, 1.5, -0.3], [0.0, 0.2, 1.0]]);
        let p = m.mul(&m.inverse().unwrap());
        for i in 0..3 {
            for j in 0..3 {
                assert!((p.0[i][j] - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        assert!(Mat3([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [0.0, 0.0, 1.0]]).inverse().is_none());
    }
}
