//! Two-view geometry: homographies and fundamental matrices from point correspondences.
//!
//! * Homography: exact 4-point solution (by mapping both point quadruples to the canonical
//!   projective basis, `H = B2 * B1^-1`), and the normalised DLT least-squares fit on any number of
//!   (weighted) correspondences.
//! * Fundamental matrix: normalised 8-point (least squares, rank 2 enforced as the nearest rank-2
//!   matrix in Frobenius norm) and the 7-point minimal solver (2-D null space + the cubic
//!   `det(a F1 + (1 - a) F2) = 0`, up to three solutions).
//! * Errors: forward / symmetric transfer error for H, Sampson and symmetric epipolar distances
//!   for F — all squared, in pixels^2.
//!
//! All public functions take pixel coordinates and normalise internally (Hartley: translate each
//! image's points to their centroid, then one isotropic scale shared by both images so that the
//! mean distance from the centroid is sqrt(2)). A shared scale keeps pixel distances proportional
//! in both images, so thresholds (including the Sampson distance, which mixes both images)
//! translate exactly into normalised units: `t_norm = t_px * scale`.

use crate::error::VerifyError;
use crate::linalg::{null_space, smallest_eigvec_psd9, sym_eigen, Mat3};

/// A point in pixels (x, y).
pub type Point2 = [f64; 2];

/// The similarity transforms that normalise both images' points (see the module notes).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalizer {
    /// Isotropic scale shared by both images (normalised = (p - c) * scale).
    pub scale: f64,
    /// Centroid of the first image's points.
    pub c1: Point2,
    /// Centroid of the second image's points.
    pub c2: Point2,
}

impl Normalizer {
    /// Fit on correspondences; None if the points are not finite or all coincide in both images.
    pub fn fit(x1: &[Point2], x2: &[Point2]) -> Option<Normalizer> {
        let n = x1.len().min(x2.len());
        if n == 0 {
            return None;
        }
        let centroid = |x: &[Point2]| {
            let (sx, sy) = x[..n].iter().fold((0.0, 0.0), |(a, b), p| (a + p[0], b + p[1]));
            [sx / n as f64, sy / n as f64]
        };
        let (c1, c2) = (centroid(x1), centroid(x2));
        let dist = |x: &[Point2], c: Point2| x[..n].iter().map(|p| ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2)).sqrt()).sum::<f64>();
        let mean = (dist(x1, c1) + dist(x2, c2)) / (2 * n) as f64;
        if !(mean.is_finite() && mean > 1e-12 * (1.0 + c1[0].abs() + c1[1].abs() + c2[0].abs() + c2[1].abs())) {
            return None;
        }
        Some(Normalizer { scale: std::f64::consts::SQRT_2 / mean, c1, c2 })
    }

    pub fn apply1(&self, p: Point2) -> Point2 {
        [(p[0] - self.c1[0]) * self.scale, (p[1] - self.c1[1]) * self.scale]
    }
    pub fn apply2(&self, p: Point2) -> Point2 {
        [(p[0] - self.c2[0]) * self.scale, (p[1] - self.c2[1]) * self.scale]
    }
    fn t(&self, c: Point2) -> Mat3 {
        let s = self.scale;
        Mat3([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])
    }
    fn t_inv(&self, c: Point2) -> Mat3 {
        let s = 1.0 / self.scale;
        Mat3([[s, 0.0, c[0]], [0.0, s, c[1]], [0.0, 0.0, 1.0]])
    }
    /// Normalising transform of image 1.
    pub fn t1(&self) -> Mat3 {
        self.t(self.c1)
    }
    /// Normalising transform of image 2.
    pub fn t2(&self) -> Mat3 {
        self.t(self.c2)
    }
    /// Pixel homography from a normalised one: `T2^-1 Hn T1`.
    pub fn denormalize_homography(&self, hn: &Mat3) -> Mat3 {
        self.t_inv(self.c2).mul(hn).mul(&self.t1()).normalized_h33()
    }
    /// Normalised homography from a pixel one: `T2 H T1^-1`.
    pub fn normalize_homography(&self, h: &Mat3) -> Mat3 {
        self.t2().mul(h).mul(&self.t_inv(self.c1))
    }
    /// Pixel fundamental matrix from a normalised one: `T2^T Fn T1`.
    pub fn denormalize_fundamental(&self, fnrm: &Mat3) -> Mat3 {
        self.t2().transpose().mul(fnrm).mul(&self.t1()).normalized()
    }
}

// ---------------------------------------------------------------------------------------------
// Homography

/// Matrix mapping the canonical projective basis (e1, e2, e3, (1,1,1)) to four points, or None if
/// three of them are collinear (relative tolerance `tol` on the signed areas).
fn basis_to_points(p: &[Point2; 4], tol: f64) -> Option<Mat3> {
    let m = Mat3([[p[0][0], p[1][0], p[2][0]], [p[0][1], p[1][1], p[2][1]], [1.0, 1.0, 1.0]]);
    // Cramer: lambda_i = det of m with column i replaced by p3, i.e. adj(m) * p3 (up to det(m)).
    let l = m.adjugate().mul_vec([p[3][0], p[3][1], 1.0]);
    let d = m.det();
    let span = p.iter().flat_map(|q| [q[0].abs(), q[1].abs()]).fold(1.0f64, f64::max);
    let t = tol * span * span;
    if d.abs() <= t || l.iter().any(|v| v.abs() <= t) {
        return None;
    }
    let mm = &m.0;
    Some(Mat3([
        [mm[0][0] * l[0], mm[0][1] * l[1], mm[0][2] * l[2]],
        [mm[1][0] * l[0], mm[1][1] * l[1], mm[1][2] * l[2]],
        [l[0], l[1], l[2]],
    ]))
}

/// The homography mapping four points `x1` onto `x2` exactly (no normalisation: callers pass
/// well-scaled coordinates). None if three points of either quadruple are (nearly) collinear.
pub(crate) fn homography_4pt_raw(x1: &[Point2; 4], x2: &[Point2; 4]) -> Option<Mat3> {
    let b1 = basis_to_points(x1, 1e-9)?;
    let b2 = basis_to_points(x2, 1e-9)?;
    let h = b2.mul(&b1.adjugate());
    if !h.is_finite() || h.frobenius() == 0.0 {
        return None;
    }
    Some(h.scale(1.0 / h.frobenius()))
}

/// Exact homography from four correspondences (pixels), normalised so that `h[2][2] = 1` when
/// possible. Errors if three points of either image are collinear.
pub fn homography_4pt(x1: &[Point2; 4], x2: &[Point2; 4]) -> Result<Mat3, VerifyError> {
    check_finite(x1, x2)?;
    let nz = Normalizer::fit(x1, x2).ok_or(VerifyError::Degenerate("coincident points"))?;
    let a: [Point2; 4] = std::array::from_fn(|i| nz.apply1(x1[i]));
    let b: [Point2; 4] = std::array::from_fn(|i| nz.apply2(x2[i]));
    if sample_collinear(&a) || sample_collinear(&b) {
        return Err(VerifyError::Degenerate("three of the four points are collinear"));
    }
    let hn = homography_4pt_raw(&a, &b).ok_or(VerifyError::Degenerate("three of the four points are collinear"))?;
    Ok(nz.denormalize_homography(&hn))
}

/// True when some three of four points are collinear (angle below ~0.6 degrees) or two coincide.
pub(crate) fn sample_collinear(p: &[Point2; 4]) -> bool {
    const TRIPLES: [(usize, usize, usize); 4] = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)];
    TRIPLES.iter().any(|&(a, b, c)| {
        let (u, v) = ([p[b][0] - p[a][0], p[b][1] - p[a][1]], [p[c][0] - p[a][0], p[c][1] - p[a][1]]);
        let cross = u[0] * v[1] - u[1] * v[0];
        let nu = u[0] * u[0] + u[1] * u[1];
        let nv = v[0] * v[0] + v[1] * v[1];
        nu <= 1e-18 || nv <= 1e-18 || cross * cross <= 1e-4 * nu * nv
    })
}

/// Oriented check of a minimal homography sample: every triple must keep its orientation
/// (a plane seen from its front side in both views maps without reflection). Mirror-image
/// samples are almost always mismatches.
pub(crate) fn sample_orientation_consistent(a: &[Point2; 4], b: &[Point2; 4]) -> bool {
    const TRIPLES: [(usize, usize, usize); 4] = [(0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)];
    let cross = |p: &[Point2; 4], (i, j, k): (usize, usize, usize)| {
        (p[j][0] - p[i][0]) * (p[k][1] - p[i][1]) - (p[j][1] - p[i][1]) * (p[k][0] - p[i][0])
    };
    TRIPLES.iter().all(|&t| cross(a, t) * cross(b, t) > 0.0)
}

/// Weighted DLT on normalised coordinates: smallest eigenvector of the 9x9 normal matrix built
/// from `(x1, x2, w)` triples (`w` multiplies the squared algebraic error). None when the points
/// do not determine H (more than one near-zero eigenvalue).
pub(crate) fn homography_dlt_iter(pts: impl Iterator<Item = (Point2, Point2, f64)>, start: Option<&Mat3>) -> Option<Mat3> {
    let mut ata = [[0.0f64; 9]; 9];
    let mut total = 0.0;
    for ([x, y], [u, v], wi) in pts {
        if wi <= 0.0 {
            continue;
        }
        total += wi;
        let r1 = [x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, -u];
        let r2 = [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, -v];
        accumulate_upper(&mut ata, &r1, wi);
        accumulate_upper(&mut ata, &r2, wi);
    }
    if total <= 0.0 {
        return None;
    }
    mirror_upper(&mut ata);
    let h = Mat3::from_row_slice(&smallest_eigvec(&ata, start)?);
    h.is_finite().then_some(h)
}

pub(crate) fn homography_dlt_raw(x1: &[Point2], x2: &[Point2], w: Option<&[f64]>) -> Option<Mat3> {
    homography_dlt_iter((0..x1.len()).map(|i| (x1[i], x2[i], w.map_or(1.0, |w| w[i]))), None)
}

/// Null vector of a normal matrix: inverse iteration from `start` when given (IRLS refits,
/// where the previous model is an excellent start), else — or if that fails — the full
/// eigendecomposition, which also rejects systems with more than one near-zero eigenvalue.
fn smallest_eigvec(ata: &[[f64; 9]; 9], start: Option<&Mat3>) -> Option<[f64; 9]> {
    if let Some(s) = start {
        if let Some(v) = smallest_eigvec_psd9(ata, &s.to_row_array()) {
            return Some(v);
        }
    }
    let (vals, vecs) = sym_eigen(ata);
    // A well-posed system has exactly one (near) zero eigenvalue.
    (vals[1] > 1e-12 * vals[8]).then_some(vecs[0])
}

#[inline]
fn accumulate_upper(ata: &mut [[f64; 9]; 9], r: &[f64; 9], w: f64) {
    for i in 0..9 {
        let wr = w * r[i];
        if wr == 0.0 {
            continue;
        }
        for j in i..9 {
            ata[i][j] += wr * r[j];
        }
    }
}

#[inline]
fn mirror_upper(ata: &mut [[f64; 9]; 9]) {
    for i in 0..9 {
        for j in 0..i {
            ata[i][j] = ata[j][i];
        }
    }
}

/// Normalised DLT homography, least squares over all correspondences (optionally weighted).
/// Minimises the algebraic error; see [`homography_refine`] for the geometric (transfer) error.
pub fn homography_dlt(x1: &[Point2], x2: &[Point2], weights: Option<&[f64]>) -> Result<Mat3, VerifyError> {
    check_pair(x1, x2, 4, weights)?;
    let nz = Normalizer::fit(x1, x2).ok_or(VerifyError::Degenerate("coincident points"))?;
    let a: Vec<Point2> = x1.iter().map(|&p| nz.apply1(p)).collect();
    let b: Vec<Point2> = x2.iter().map(|&p| nz.apply2(p)).collect();
    let hn = homography_dlt_raw(&a, &b, weights).ok_or(VerifyError::Degenerate("homography is not determined by these points (collinear?)"))?;
    Ok(nz.denormalize_homography(&hn))
}

/// Iteratively reweighted DLT: each row is divided by the current `h3 . x1`, which turns the
/// algebraic error into the forward transfer error, so the fixed point minimises
/// `sum w_i |x2_i - H x1_i|^2`. `iterations` refits starting from the plain DLT.
pub fn homography_refine(x1: &[Point2], x2: &[Point2], weights: Option<&[f64]>, iterations: usize) -> Result<Mat3, VerifyError> {
    check_pair(x1, x2, 4, weights)?;
    let nz = Normalizer::fit(x1, x2).ok_or(VerifyError::Degenerate("coincident points"))?;
    let a: Vec<Point2> = x1.iter().map(|&p| nz.apply1(p)).collect();
    let b: Vec<Point2> = x2.iter().map(|&p| nz.apply2(p)).collect();
    let deg = VerifyError::Degenerate("homography is not determined by these points (collinear?)");
    let mut h = homography_dlt_raw(&a, &b, weights).ok_or(deg.clone())?;
    let mut w = vec![0.0; a.len()];
    for _ in 0..iterations {
        for (i, wi) in w.iter_mut().enumerate() {
            let d = h.0[2][0] * a[i][0] + h.0[2][1] * a[i][1] + h.0[2][2];
            *wi = weights.map_or(1.0, |w| w[i]) / (d * d).max(1e-12);
        }
        h = homography_dlt_raw(&a, &b, Some(&w)).ok_or(deg.clone())?;
    }
    Ok(nz.denormalize_homography(&h))
}

/// Squared forward transfer error `|x2 - H x1|^2` (infinite when x1 maps to infinity).
#[inline]
pub fn transfer_error_sq(h: &Mat3, x1: Point2, x2: Point2) -> f64 {
    let m = &h.0;
    let w = m[2][0] * x1[0] + m[2][1] * x1[1] + m[2][2];
    if w.abs() < 1e-300 {
        return f64::INFINITY;
    }
    let u = (m[0][0] * x1[0] + m[0][1] * x1[1] + m[0][2]) / w;
    let v = (m[1][0] * x1[0] + m[1][1] * x1[1] + m[1][2]) / w;
    (u - x2[0]).powi(2) + (v - x2[1]).powi(2)
}

/// Squared symmetric transfer error `|x2 - H x1|^2 + |x1 - H^-1 x2|^2`; `h_inv` is H's inverse.
#[inline]
pub fn symmetric_transfer_error_sq(h: &Mat3, h_inv: &Mat3, x1: Point2, x2: Point2) -> f64 {
    transfer_error_sq(h, x1, x2) + transfer_error_sq(h_inv, x2, x1)
}

// ---------------------------------------------------------------------------------------------
// Fundamental matrix

/// Row of the epipolar constraint `x2^T F x1 = 0` for F's entries in row-major order.
#[inline]
fn epipolar_row(p1: Point2, p2: Point2) -> [f64; 9] {
    let ([x, y], [u, v]) = (p1, p2);
    [u * x, u * y, u, v * x, v * y, v, x, y, 1.0]
}

/// The nearest rank-2 matrix (Frobenius): `F (I - v v^T)` with v the right singular vector of
/// the smallest singular value (smallest eigenvector of F^T F).
pub fn enforce_rank2(f: &Mat3) -> Mat3 {
    let ftf = f.transpose().mul(f);
    let (_, vecs) = sym_eigen(&ftf.0);
    let v = vecs[0];
    let fv = f.mul_vec(v);
    let mut r = f.0;
    for (i, row) in r.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x -= fv[i] * v[j];
        }
    }
    Mat3(r)
}

/// Weighted 8-point fit on normalised coordinates from `(x1, x2, w)` triples, rank 2 enforced,
/// unit Frobenius norm.
pub(crate) fn fundamental_8pt_iter(pts: impl Iterator<Item = (Point2, Point2, f64)>, start: Option<&Mat3>) -> Option<Mat3> {
    let mut ata = [[0.0f64; 9]; 9];
    let mut total = 0.0;
    for (p, q, wi) in pts {
        if wi <= 0.0 {
            continue;
        }
        total += wi;
        accumulate_upper(&mut ata, &epipolar_row(p, q), wi);
    }
    if total <= 0.0 {
        return None;
    }
    mirror_upper(&mut ata);
    let f = enforce_rank2(&Mat3::from_row_slice(&smallest_eigvec(&ata, start)?));
    (f.is_finite() && f.frobenius() > 0.0).then(|| f.scale(1.0 / f.frobenius()))
}

pub(crate) fn fundamental_8pt_raw(x1: &[Point2], x2: &[Point2], w: Option<&[f64]>) -> Option<Mat3> {
    fundamental_8pt_iter((0..x1.len()).map(|i| (x1[i], x2[i], w.map_or(1.0, |w| w[i]))), None)
}

/// Minimal 8-point solution on normalised coordinates: the null vector of the 8 x 9 system by
/// elimination (much cheaper than the eigen-solver of the least-squares fit), rank 2 enforced.
pub(crate) fn fundamental_8pt_minimal(x1: &[Point2], x2: &[Point2]) -> Option<Mat3> {
    let a: [[f64; 9]; 8] = std::array::from_fn(|i| epipolar_row(x1[i], x2[i]));
    let ns = null_space(&a)?;
    let f = enforce_rank2(&Mat3::from_row_slice(&ns[0]));
    (f.is_finite() && f.frobenius() > 0.0).then(|| f.scale(1.0 / f.frobenius()))
}

/// 7-point solutions on normalised coordinates (1 to 3 matrices, each rank 2, unit norm).
pub(crate) fn fundamental_7pt_raw(x1: &[Point2], x2: &[Point2], out: &mut Vec<Mat3>) {
    out.clear();
    let a: [[f64; 9]; 7] = std::array::from_fn(|i| epipolar_row(x1[i], x2[i]));
    let Some(ns) = null_space(&a) else { return };
    let (f1, f2) = (Mat3::from_row_slice(&ns[0]), Mat3::from_row_slice(&ns[1]));
    let at = |t: f64| {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = t * f1.0[i][j] + (1.0 - t) * f2.0[i][j];
            }
        }
        Mat3(m)
    };
    // det(t F1 + (1 - t) F2) is a cubic in t: recover its coefficients from four values.
    let (p0, p1, pm1, p2) = (at(0.0).det(), at(1.0).det(), at(-1.0).det(), at(2.0).det());
    let c0 = p0;
    let c2 = 0.5 * (p1 + pm1) - c0;
    let odd = 0.5 * (p1 - pm1); // c1 + c3
    let c3 = (p2 - c0 - 4.0 * c2 - 2.0 * odd) / 6.0;
    let c1 = odd - c3;
    for t in crate::linalg::cubic_real_roots(c3, c2, c1, c0) {
        let f = at(t);
        let n = f.frobenius();
        if n > 0.0 && f.is_finite() {
            out.push(f.scale(1.0 / n));
        }
    }
}

/// Normalised 8-point fundamental matrix (least squares over >= 8 correspondences, optionally
/// weighted), rank 2 enforced, unit Frobenius norm, such that `x2^T F x1 = 0`.
pub fn fundamental_8pt(x1: &[Point2], x2: &[Point2], weights: Option<&[f64]>) -> Result<Mat3, VerifyError> {
    check_pair(x1, x2, 8, weights)?;
    let nz = Normalizer::fit(x1, x2).ok_or(VerifyError::Degenerate("coincident points"))?;
    let a: Vec<Point2> = x1.iter().map(|&p| nz.apply1(p)).collect();
    let b: Vec<Point2> = x2.iter().map(|&p| nz.apply2(p)).collect();
    let f = fundamental_8pt_raw(&a, &b, weights).ok_or(VerifyError::Degenerate("fundamental matrix is not determined by these points"))?;
    Ok(nz.denormalize_fundamental(&f))
}

/// Fundamental matrices through exactly seven correspondences (1 to 3 real solutions).
pub fn fundamental_7pt(x1: &[Point2; 7], x2: &[Point2; 7]) -> Result<Vec<Mat3>, VerifyError> {
    check_finite(x1, x2)?;
    let nz = Normalizer::fit(x1, x2).ok_or(VerifyError::Degenerate("coincident points"))?;
    let a: Vec<Point2> = x1.iter().map(|&p| nz.apply1(p)).collect();
    let b: Vec<Point2> = x2.iter().map(|&p| nz.apply2(p)).collect();
    let mut out = Vec::new();
    fundamental_7pt_raw(&a, &b, &mut out);
    if out.is_empty() {
        return Err(VerifyError::Degenerate("seven-point system is rank deficient"));
    }
    Ok(out.iter().map(|f| nz.denormalize_fundamental(f)).collect())
}

/// Iteratively reweighted 8-point: each equation is divided by the gradient norm of the
/// current F (the Sampson denominator), so the fixed point minimises the Sampson error
/// `sum w_i e_i^2 / |grad e_i|^2`.
pub fn fundamental_refine(x1: &[Point2], x2: &[Point2], weights: Option<&[f64]>, iterations: usize) -> Result<Mat3, VerifyError> {
    check_pair(x1, x2, 8, weights)?;
    let nz = Normalizer::fit(x1, x2).ok_or(VerifyError::Degenerate("coincident points"))?;
    let a: Vec<Point2> = x1.iter().map(|&p| nz.apply1(p)).collect();
    let b: Vec<Point2> = x2.iter().map(|&p| nz.apply2(p)).collect();
    let deg = VerifyError::Degenerate("fundamental matrix is not determined by these points");
    let mut f = fundamental_8pt_raw(&a, &b, weights).ok_or(deg.clone())?;
    let mut w = vec![0.0; a.len()];
    for _ in 0..iterations {
        for (i, wi) in w.iter_mut().enumerate() {
            *wi = weights.map_or(1.0, |w| w[i]) / sampson_denominator(&f, a[i], b[i]).max(1e-12);
        }
        f = fundamental_8pt_raw(&a, &b, Some(&w)).ok_or(deg.clone())?;
    }
    Ok(nz.denormalize_fundamental(&f))
}

/// `|grad_(x1,x2) (x2^T F x1)|^2`: the Sampson denominator.
#[inline]
pub(crate) fn sampson_denominator(f: &Mat3, x1: Point2, x2: Point2) -> f64 {
    let m = &f.0;
    let a = m[0][0] * x1[0] + m[0][1] * x1[1] + m[0][2];
    let b = m[1][0] * x1[0] + m[1][1] * x1[1] + m[1][2];
    let d = m[0][0] * x2[0] + m[1][0] * x2[1] + m[2][0];
    let e = m[0][1] * x2[0] + m[1][1] * x2[1] + m[2][1];
    a * a + b * b + d * d + e * e
}

/// Squared Sampson distance of a correspondence to F: `(x2^T F x1)^2 / |grad|^2`, the
/// first-order approximation of the squared 4-D distance to the nearest consistent pair.
#[inline]
pub fn sampson_error_sq(f: &Mat3, x1: Point2, x2: Point2) -> f64 {
    let m = &f.0;
    let a = m[0][0] * x1[0] + m[0][1] * x1[1] + m[0][2];
    let b = m[1][0] * x1[0] + m[1][1] * x1[1] + m[1][2];
    let c = m[2][0] * x1[0] + m[2][1] * x1[1] + m[2][2];
    let d = m[0][0] * x2[0] + m[1][0] * x2[1] + m[2][0];
    let e = m[0][1] * x2[0] + m[1][1] * x2[1] + m[2][1];
    let num = x2[0] * a + x2[1] * b + c;
    let den = a * a + b * b + d * d + e * e;
    if den <= 0.0 {
        return f64::INFINITY;
    }
    num * num / den
}

/// Squared symmetric epipolar distance: distance of x2 to the line F x1 squared plus that of
/// x1 to F^T x2 squared.
pub fn symmetric_epipolar_distance_sq(f: &Mat3, x1: Point2, x2: Point2) -> f64 {
    let l2 = f.mul_vec([x1[0], x1[1], 1.0]);
    let l1 = f.transpose().mul_vec([x2[0], x2[1], 1.0]);
    let num = x2[0] * l2[0] + x2[1] * l2[1] + l2[2];
    let (d2, d1) = (l2[0] * l2[0] + l2[1] * l2[1], l1[0] * l1[0] + l1[1] * l1[1]);
    if d1 <= 0.0 || d2 <= 0.0 {
        return f64::INFINITY;
    }
    num * num * (1.0 / d2 + 1.0 / d1)
}

/// Epipole in image 2 (left null vector of F: `e2^T F = 0`), as the largest cross product of
/// two of F's columns. None for a rank < 2 matrix.
pub(crate) fn left_epipole(f: &Mat3) -> Option<[f64; 3]> {
    let col = |j: usize| [f.0[0][j], f.0[1][j], f.0[2][j]];
    let cross = |a: [f64; 3], b: [f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let cands = [cross(col(0), col(1)), cross(col(0), col(2)), cross(col(1), col(2))];
    let best = cands.iter().copied().max_by(|a, b| {
        let na = a.iter().map(|v| v * v).sum::<f64>();
        let nb = b.iter().map(|v| v * v).sum::<f64>();
        na.total_cmp(&nb)
    })?;
    (best.iter().map(|v| v * v).sum::<f64>() > 1e-24).then_some(best)
}

/// Oriented epipolar constraint (Chum, Werner & Matas 2004): for correspondences of points in
/// front of both cameras, `(e2 x x2_i) . (F x1_i)` has the same sign for every i.
pub(crate) fn oriented_consistent(f: &Mat3, e2: [f64; 3], x1: &[Point2], x2: &[Point2]) -> bool {
    let mut sign = 0.0f64;
    for (p, q) in x1.iter().zip(x2) {
        let fx = f.mul_vec([p[0], p[1], 1.0]);
        let ex = [e2[1] - e2[2] * q[1], e2[2] * q[0] - e2[0], e2[0] * q[1] - e2[1] * q[0]];
        let s = ex[0] * fx[0] + ex[1] * fx[1] + ex[2] * fx[2];
        if sign == 0.0 {
            sign = s.signum();
        } else if s * sign < 0.0 {
            return false;
        }
    }
    true
}

// ---------------------------------------------------------------------------------------------
// Input checks

pub(crate) fn check_finite(x1: &[Point2], x2: &[Point2]) -> Result<(), VerifyError> {
    if x1.iter().chain(x2).flatten().any(|v| !v.is_finite()) {
        return Err(VerifyError::NonFinite("point coordinates"));
    }
    Ok(())
}

pub(crate) fn check_pair(x1: &[Point2], x2: &[Point2], needed: usize, weights: Option<&[f64]>) -> Result<(), VerifyError> {
    if x1.len() != x2.len() {
        return Err(VerifyError::Shape(format!("{} points in image 1 but {} in image 2", x1.len(), x2.len())));
    }
    if let Some(w) = weights {
        if w.len() != x1.len() {
            return Err(VerifyError::Shape(format!("{} weights for {} correspondences", w.len(), x1.len())));
        }
        if w.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(VerifyError::NonFinite("weights must be finite and non-negative"));
        }
    }
    let used = weights.map_or(x1.len(), |w| w.iter().filter(|&&v| v > 0.0).count());
    if used < needed {
        return Err(VerifyError::TooFewPoints { needed, got: used });
    }
    check_finite(x1, x2)
}
