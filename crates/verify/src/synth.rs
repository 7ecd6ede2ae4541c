//! Synthetic two-view data with known geometry, for the tests, the benchmarks and the OpenCV
//! comparison: planted homographies and fundamental matrices (a 3-D scene seen by two
//! calibrated cameras), Gaussian pixel noise, uniform outliers, and planted descriptor matches.
//! Also a minimal `.npy` writer / reader (little-endian f64 / f32, C order).

use crate::geometry::{self, Point2};
use crate::linalg::Mat3;
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Image size the generators use (VGA, like the 640x480 XFeat inputs).
pub const WIDTH: f64 = 640.0;
pub const HEIGHT: f64 = 480.0;

/// Standard normal sample (Box-Muller).
pub fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

/// Correspondences with ground truth.
#[derive(Clone, Debug)]
pub struct PlantedPairs {
    pub x1: Vec<Point2>,
    pub x2: Vec<Point2>,
    /// Per correspondence: planted inlier.
    pub is_inlier: Vec<bool>,
    /// The true model (H with `x2 ~ H x1`, or F with `x2^T F x1 = 0`).
    pub model: Mat3,
    /// Noise-free true correspondences held out for measuring a model's error.
    pub eval_x1: Vec<Point2>,
    pub eval_x2: Vec<Point2>,
}

fn inside(p: Point2) -> bool {
    p[0] >= 0.0 && p[0] < WIDTH && p[1] >= 0.0 && p[1] < HEIGHT
}

fn uniform_point(rng: &mut ChaCha8Rng) -> Point2 {
    [rng.random_range(0.0..WIDTH), rng.random_range(0.0..HEIGHT)]
}

fn apply_h(h: &Mat3, p: Point2) -> Point2 {
    let v = h.mul_vec([p[0], p[1], 1.0]);
    [v[0] / v[2], v[1] / v[2]]
}

/// Shuffle correspondences (Fisher-Yates) so inliers are not grouped.
fn shuffle(rng: &mut ChaCha8Rng, x1: &mut [Point2], x2: &mut [Point2], inl: &mut [bool]) {
    for i in (1..x1.len()).rev() {
        let j = rng.random_range(0..=i);
        x1.swap(i, j);
        x2.swap(i, j);
        inl.swap(i, j);
    }
}

/// A random realistic homography between two VGA views: the image corners moved by up to
/// `max_shift` pixels each (perspective + scale + translation), orientation kept.
pub fn random_homography(rng: &mut ChaCha8Rng, max_shift: f64) -> Mat3 {
    let corners = [[0.0, 0.0], [WIDTH, 0.0], [WIDTH, HEIGHT], [0.0, HEIGHT]];
    loop {
        let moved: [Point2; 4] = std::array::from_fn(|i| [corners[i][0] + rng.random_range(-max_shift..max_shift), corners[i][1] + rng.random_range(-max_shift..max_shift)]);
        if let Ok(h) = geometry::homography_4pt(&corners, &moved) {
            return h;
        }
    }
}

/// `n_in` inliers of a random homography (noise `sigma` px per coordinate in both images) and
/// `n_out` uniform outliers, shuffled.
pub fn planted_homography(n_in: usize, n_out: usize, sigma: f64, seed: u64) -> PlantedPairs {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let h = random_homography(&mut rng, 80.0);
    let (mut x1, mut x2, mut inl) = (Vec::new(), Vec::new(), Vec::new());
    while x1.len() < n_in {
        let p = uniform_point(&mut rng);
        let q = apply_h(&h, p);
        if !inside(q) {
            continue;
        }
        x1.push([p[0] + sigma * gauss(&mut rng), p[1] + sigma * gauss(&mut rng)]);
        x2.push([q[0] + sigma * gauss(&mut rng), q[1] + sigma * gauss(&mut rng)]);
        inl.push(true);
    }
    for _ in 0..n_out {
        x1.push(uniform_point(&mut rng));
        x2.push(uniform_point(&mut rng));
        inl.push(false);
    }
    shuffle(&mut rng, &mut x1, &mut x2, &mut inl);
    // Evaluation: a 16 x 12 grid of image-1 points that land in image 2.
    let (mut e1, mut e2) = (Vec::new(), Vec::new());
    for i in 0..16 {
        for j in 0..12 {
            let p = [(i as f64 + 0.5) * WIDTH / 16.0, (j as f64 + 0.5) * HEIGHT / 12.0];
            let q = apply_h(&h, p);
            if inside(q) {
                e1.push(p);
                e2.push(q);
            }
        }
    }
    PlantedPairs { x1, x2, is_inlier: inl, model: h, eval_x1: e1, eval_x2: e2 }
}

/// Two calibrated cameras (K = [f 0 cx; 0 f cy; 0 0 1], camera 1 at the origin) looking at a
/// 3-D scene.
#[derive(Clone, Debug)]
pub struct TwoViews {
    pub k: Mat3,
    /// Rotation and translation of camera 2: X2 = R X1 + t.
    pub r: Mat3,
    pub t: [f64; 3],
}

impl TwoViews {
    /// A random pair: focal 500 px, camera 2 rotated by up to ~10 degrees and moved 0.5-1.5 m.
    pub fn random(rng: &mut ChaCha8Rng) -> TwoViews {
        let k = Mat3([[500.0, 0.0, WIDTH / 2.0], [0.0, 500.0, HEIGHT / 2.0], [0.0, 0.0, 1.0]]);
        let axis = [gauss(rng), gauss(rng), gauss(rng)];
        let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
        let angle = rng.random_range(0.05..0.18);
        let r = rodrigues([axis[0] / n * angle, axis[1] / n * angle, axis[2] / n * angle]);
        let dir: [f64; 3] = [rng.random_range(-1.0..1.0), rng.random_range(-0.3..0.3), rng.random_range(-0.5..0.5)];
        let dn = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
        let len = rng.random_range(0.5..1.5);
        TwoViews { k, r, t: [dir[0] / dn * len, dir[1] / dn * len, dir[2] / dn * len] }
    }

    /// F = K^-T [t]x R K^-1 (unit Frobenius norm).
    pub fn fundamental(&self) -> Mat3 {
        let t = self.t;
        let tx = Mat3([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]);
        let kinv = self.k.inverse().expect("K is invertible");
        kinv.transpose().mul(&tx).mul(&self.r).mul(&kinv).normalized()
    }

    /// Projections of a 3-D point (camera-1 frame) into both images, None if behind a camera.
    pub fn project(&self, x: [f64; 3]) -> Option<(Point2, Point2)> {
        let x2 = self.r.mul_vec(x);
        let x2 = [x2[0] + self.t[0], x2[1] + self.t[1], x2[2] + self.t[2]];
        if x[2] <= 0.1 || x2[2] <= 0.1 {
            return None;
        }
        let p = self.k.mul_vec([x[0] / x[2], x[1] / x[2], 1.0]);
        let q = self.k.mul_vec([x2[0] / x2[2], x2[1] / x2[2], 1.0]);
        Some(([p[0], p[1]], [q[0], q[1]]))
    }
}

/// Rotation matrix of a rotation vector.
pub fn rodrigues(w: [f64; 3]) -> Mat3 {
    let th = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    if th < 1e-15 {
        return Mat3::IDENTITY;
    }
    let k = [w[0] / th, w[1] / th, w[2] / th];
    let kx = Mat3([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]]);
    let kx2 = kx.mul(&kx);
    let mut r = Mat3::IDENTITY.0;
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] += th.sin() * kx.0[i][j] + (1.0 - th.cos()) * kx2.0[i][j];
        }
    }
    Mat3(r)
}

/// A random 3-D point in front of camera 1 that projects inside both images.
fn scene_point(rng: &mut ChaCha8Rng, v: &TwoViews) -> (Point2, Point2) {
    loop {
        // A deep scene (4-30 m) spread over the field of view: no dominant plane.
        let z = rng.random_range(4.0..30.0);
        let px = uniform_point(rng);
        let x = [(px[0] - WIDTH / 2.0) / 500.0 * z, (px[1] - HEIGHT / 2.0) / 500.0 * z, z];
        if let Some((p, q)) = v.project(x) {
            if inside(p) && inside(q) {
                return (p, q);
            }
        }
    }
}

/// `n_in` correspondences of a random 3-D scene seen by two cameras (noise `sigma` px per
/// coordinate in both images) and `n_out` uniform outliers, shuffled; 1000 noise-free
/// correspondences held out for evaluation.
pub fn planted_fundamental(n_in: usize, n_out: usize, sigma: f64, seed: u64) -> PlantedPairs {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let views = TwoViews::random(&mut rng);
    let (mut x1, mut x2, mut inl) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..n_in {
        let (p, q) = scene_point(&mut rng, &views);
        x1.push([p[0] + sigma * gauss(&mut rng), p[1] + sigma * gauss(&mut rng)]);
        x2.push([q[0] + sigma * gauss(&mut rng), q[1] + sigma * gauss(&mut rng)]);
        inl.push(true);
    }
    for _ in 0..n_out {
        x1.push(uniform_point(&mut rng));
        x2.push(uniform_point(&mut rng));
        inl.push(false);
    }
    shuffle(&mut rng, &mut x1, &mut x2, &mut inl);
    let (mut e1, mut e2) = (Vec::new(), Vec::new());
    for _ in 0..1000 {
        let (p, q) = scene_point(&mut rng, &views);
        e1.push(p);
        e2.push(q);
    }
    PlantedPairs { x1, x2, is_inlier: inl, model: views.fundamental(), eval_x1: e1, eval_x2: e2 }
}

/// Mean forward transfer error (px) of `h` on the held-out true correspondences.
pub fn homography_error(h: &Mat3, p: &PlantedPairs) -> f64 {
    let s: f64 = p.eval_x1.iter().zip(&p.eval_x2).map(|(&a, &b)| geometry::transfer_error_sq(h, a, b).sqrt()).sum();
    s / p.eval_x1.len() as f64
}

/// Mean Sampson distance (px) of the held-out true correspondences to `f`.
pub fn fundamental_error(f: &Mat3, p: &PlantedPairs) -> f64 {
    let s: f64 = p.eval_x1.iter().zip(&p.eval_x2).map(|(&a, &b)| geometry::sampson_error_sq(f, a, b).sqrt()).sum();
    s / p.eval_x1.len() as f64
}

/// (precision, recall) of an inlier mask against the planted inliers.
pub fn mask_quality(mask: &[bool], truth: &[bool]) -> (f64, f64) {
    let tp = mask.iter().zip(truth).filter(|(m, t)| **m && **t).count() as f64;
    let found = mask.iter().filter(|m| **m).count() as f64;
    let real = truth.iter().filter(|t| **t).count() as f64;
    (if found > 0.0 { tp / found } else { 0.0 }, if real > 0.0 { tp / real } else { 0.0 })
}

// ---------------------------------------------------------------------------------------------
// Descriptors

/// `n` random unit vectors of dimension `d`.
pub fn random_unit(rng: &mut ChaCha8Rng, n: usize, d: usize) -> Array2<f32> {
    let mut a = Array2::from_shape_fn((n, d), |_| gauss(rng) as f32);
    crate::quant::l2_normalize_rows(&mut a);
    a
}

/// `src` perturbed by isotropic noise of total norm ~`noise` and renormalised.
pub fn perturb(rng: &mut ChaCha8Rng, src: &Array2<f32>, noise: f32) -> Array2<f32> {
    let d = src.ncols() as f32;
    let mut a = src.mapv(|v| v) + Array2::from_shape_fn(src.dim(), |_| gauss(rng) as f32 * noise / d.sqrt());
    crate::quant::l2_normalize_rows(&mut a);
    a
}

// ---------------------------------------------------------------------------------------------
// Whole feature sets

/// Local features of one image: (N, 2) keypoints in pixels and (N, D) unit descriptors.
#[derive(Clone, Debug)]
pub struct Features {
    pub kp: Array2<f32>,
    pub desc: Array2<f32>,
}

/// A query and a candidate of `n` features each. `n_common` of the candidate's features
/// re-observe query features (descriptor noise `desc_noise`); when `geometric` they sit where a
/// random homography maps the query keypoint (plus `px_noise` px), otherwise at random
/// positions (a hard negative: descriptor matches without geometry). The other features are
/// independent on both sides. Rows are shuffled.
pub fn feature_pair(n: usize, n_common: usize, dim: usize, desc_noise: f32, px_noise: f64, geometric: bool, seed: u64) -> (Features, Features) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let h = random_homography(&mut rng, 60.0);
    let qdesc = random_unit(&mut rng, n, dim);
    let mut qkp = Array2::zeros((n, 2));
    let mut ckp = Array2::zeros((n, 2));
    let mut cdesc = random_unit(&mut rng, n, dim);
    let common = perturb(&mut rng, &qdesc, desc_noise);
    for i in 0..n {
        let p = loop {
            let p = uniform_point(&mut rng);
            if !geometric || i >= n_common || inside(apply_h(&h, p)) {
                break p;
            }
        };
        qkp[[i, 0]] = p[0] as f32;
        qkp[[i, 1]] = p[1] as f32;
        let c = if i < n_common {
            cdesc.row_mut(i).assign(&common.row(i));
            if geometric {
                let q = apply_h(&h, p);
                [q[0] + px_noise * gauss(&mut rng), q[1] + px_noise * gauss(&mut rng)]
            } else {
                uniform_point(&mut rng)
            }
        } else {
            uniform_point(&mut rng)
        };
        ckp[[i, 0]] = c[0] as f32;
        ckp[[i, 1]] = c[1] as f32;
    }
    // Shuffle the candidate's rows so indices carry no information.
    let mut perm: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        perm.swap(i, rng.random_range(0..=i));
    }
    let ckp = Array2::from_shape_fn((n, 2), |(i, k)| ckp[[perm[i], k]]);
    let cdesc = Array2::from_shape_fn((n, dim), |(i, k)| cdesc[[perm[i], k]]);
    (Features { kp: qkp, desc: qdesc }, Features { kp: ckp, desc: cdesc })
}
