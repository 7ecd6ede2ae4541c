//! The little dense linear algebra OPQ needs: transposes and the orthogonal polar factor.
//!
//! OPQ's rotation update is an orthogonal Procrustes problem, whose answer is the orthogonal
//! factor U V^T of an SVD. Rather than a full SVD, the polar factor is found by Newton–Schulz
//! iteration (A <- A (3I - A^T A) / 2), which needs only matrix products and so runs on gemm.

use crate::gemm::par_matmul_abt;

/// Transposes a row-major rows x cols matrix.
pub fn transpose(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; rows * cols];
    const B: usize = 32;
    for r0 in (0..rows).step_by(B) {
        for c0 in (0..cols).step_by(B) {
            for r in r0..(r0 + B).min(rows) {
                for c in c0..(c0 + B).min(cols) {
                    t[c * rows + r] = a[r * cols + c];
                }
            }
        }
    }
    t
}

/// `a^T b` for row-major a (n x p) and b (n x q): a p x q matrix.
pub fn at_b(a: &[f32], b: &[f32], n: usize, p: usize, q: usize) -> Vec<f32> {
    let at = transpose(a, n, p);
    let bt = transpose(b, n, q);
    let mut out = vec![0.0; p * q];
    par_matmul_abt(&at, &bt, p, q, n, &mut out);
    out
}

/// The orthogonal matrix nearest to square `m` (d x d): U V^T where m = U S V^T.
///
/// A tiny multiple of the identity is added first so a rank-deficient `m` still yields an
/// orthogonal result; it changes the answer negligibly for well-conditioned inputs.
pub fn polar_orthogonal(m: &[f32], d: usize) -> Vec<f32> {
    let fro = m.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>().sqrt().max(1e-30);
    let mut a: Vec<f32> = m.iter().map(|&v| (v as f64 / fro) as f32).collect();
    let eps = 1e-4 / (d as f32).sqrt();
    for i in 0..d {
        a[i * d + i] += eps;
    }
    let mut g = vec![0.0f32; d * d];
    let mut next = vec![0.0f32; d * d];
    for _ in 0..200 {
        let at = transpose(&a, d, d);
        // g = a^T a
        par_matmul_abt(&at, &at, d, d, d, &mut g);
        let err: f64 = (0..d * d)
            .map(|i| {
                let e = g[i] as f64 - if i % (d + 1) == 0 { 1.0 } else { 0.0 };
                e * e
            })
            .sum::<f64>()
            .sqrt();
        if err < 1e-5 * (d as f64).sqrt() {
            break;
        }
        // next = a (3I - g) / 2  (g is symmetric, so a * g^T = a * g)
        for (i, v) in g.iter_mut().enumerate() {
            *v = if i % (d + 1) == 0 { 1.5 - 0.5 * *v } else { -0.5 * *v };
        }
        par_matmul_abt(&a, &g, d, d, d, &mut next);
        std::mem::swap(&mut a, &mut next);
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn polar_of_scaled_rotation_is_the_rotation() {
        let d = 24;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let m: Vec<f32> = (0..d * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let q = polar_orthogonal(&m, d);
        // Orthogonal: q^T q = I.
        let qtq = at_b(&q, &q, d, d, d);
        for i in 0..d {
            for j in 0..d {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((qtq[i * d + j] - want).abs() < 1e-3, "q^T q [{i},{j}] = {}", qtq[i * d + j]);
            }
        }
        // Idempotent on orthogonal input (polar(q) = q) and scale invariant.
        let q2: Vec<f32> = q.iter().map(|v| v * 5.0).collect();
        let back = polar_orthogonal(&q2, d);
        assert!(q.iter().zip(&back).all(|(a, b)| (a - b).abs() < 1e-3));
        // It maximises trace(q^T m) among orthogonal matrices: beats the identity.
        let tr = |r: &[f32]| (0..d).map(|i| (0..d).map(|k| r[k * d + i] * m[k * d + i]).sum::<f32>()).sum::<f32>();
        let ident: Vec<f32> = (0..d * d).map(|i| if i % (d + 1) == 0 { 1.0 } else { 0.0 }).collect();
        assert!(tr(&q) >= tr(&ident));
    }
}
