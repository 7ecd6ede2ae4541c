//! The pooled training vectors of the descriptor PCA, held compactly.
//!
//! SPVP's 215,040-D vectors of 10,000 training images are 8.6 GB as f32: more than the PCA
//! itself needs, and the reason the paper's configuration could not be trained on an ordinary
//! machine. Wide matrices are therefore held as f16 (half the memory) and handed to the PCA a
//! column block at a time ([`vpr_linalg::Pca::fit_columns`]), so they never exist as f32.
//!
//! Unit-length vectors of that width have entries around 1/sqrt(d) ~ 2e-3, where f16 is already
//! close to its subnormal range (below 6e-5 it loses relative precision), so rows are stored
//! scaled by sqrt(d) and scaled back when read: the PCA sees the original values to f16's
//! relative precision (~5e-4), far below the sampling noise of a few thousand training vectors.

use half::f16;
use half::slice::HalfFloatSliceExt;
use ndarray::Array2;
use rayon::prelude::*;
use vpr_linalg::pca::{Pca, PcaConfig};

/// Above this many bytes as f32 the matrix is held as f16.
pub const F16_ABOVE_BYTES: u64 = 1 << 30;

/// `n` pooled vectors of dimension `d`, row-major.
pub enum PooledMatrix {
    F32(Array2<f32>),
    F16 { n: usize, d: usize, scale: f32, data: Vec<f16> },
}

impl PooledMatrix {
    /// Zeroed storage for `n x d`, f16 when f32 would take more than [`F16_ABOVE_BYTES`].
    pub fn zeros(n: usize, d: usize) -> Self {
        if (n as u64) * (d as u64) * 4 > F16_ABOVE_BYTES {
            PooledMatrix::F16 { n, d, scale: (d as f32).sqrt(), data: vec![f16::ZERO; n * d] }
        } else {
            PooledMatrix::F32(Array2::zeros((n, d)))
        }
    }

    /// Bytes per stored value for `n x d` (what [`PooledMatrix::zeros`] would pick).
    pub fn bytes_per_value(n: usize, d: usize) -> u64 {
        if (n as u64) * (d as u64) * 4 > F16_ABOVE_BYTES {
            2
        } else {
            4
        }
    }

    pub fn dim(&self) -> (usize, usize) {
        match self {
            PooledMatrix::F32(m) => m.dim(),
            PooledMatrix::F16 { n, d, .. } => (*n, *d),
        }
    }

    /// Stores row `i`.
    pub fn set_row(&mut self, i: usize, v: &[f32]) {
        match self {
            PooledMatrix::F32(m) => m.row_mut(i).assign(&ndarray::ArrayView1::from(v)),
            PooledMatrix::F16 { d, scale, data, .. } => {
                let s = *scale;
                data[i * *d..(i + 1) * *d].iter_mut().zip(v).for_each(|(o, &x)| *o = f16::from_f32(x * s));
            }
        }
    }

    /// Row `i` as f32 (scaled back).
    pub fn row(&self, i: usize) -> Vec<f32> {
        match self {
            PooledMatrix::F32(m) => m.row(i).to_vec(),
            PooledMatrix::F16 { d, scale, data, .. } => {
                let mut out = vec![0.0f32; *d];
                data[i * *d..(i + 1) * *d].convert_to_f32_slice(&mut out);
                let inv = 1.0 / *scale;
                out.iter_mut().for_each(|x| *x *= inv);
                out
            }
        }
    }

    /// Columns `c0..c1` of row `i` as f32.
    pub fn block(&self, i: usize, c0: usize, c1: usize) -> Vec<f32> {
        match self {
            PooledMatrix::F32(m) => m.row(i).iter().skip(c0).take(c1 - c0).copied().collect(),
            PooledMatrix::F16 { d, scale, data, .. } => {
                let mut out = vec![0.0f32; c1 - c0];
                data[i * *d + c0..i * *d + c1].convert_to_f32_slice(&mut out);
                let inv = 1.0 / *scale;
                out.iter_mut().for_each(|x| *x *= inv);
                out
            }
        }
    }

    /// A PCA of the rows: in place for f32, a column block at a time for f16.
    pub fn fit_pca(&self, cfg: &PcaConfig) -> vpr_linalg::Result<Pca> {
        match self {
            PooledMatrix::F32(m) => Pca::fit_with(m.view(), cfg),
            PooledMatrix::F16 { n, d, scale, data } => {
                let (n, d, inv) = (*n, *d, 1.0 / *scale);
                Pca::fit_columns(n, d, cfg, |c0, c1, out: &mut [f32]| {
                    let w = c1 - c0;
                    out.par_chunks_mut(w).enumerate().for_each(|(i, row)| {
                        data[i * d + c0..i * d + c1].convert_to_f32_slice(row);
                        row.iter_mut().for_each(|x| *x *= inv);
                    });
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_storage_fits_the_same_pca_as_f32() {
        // 60 unit vectors of dimension 4000 with a dominant direction.
        let (n, d) = (60, 4000);
        let mut f32m = PooledMatrix::F32(Array2::zeros((n, d)));
        let mut f16m = PooledMatrix::F16 { n, d, scale: (d as f32).sqrt(), data: vec![f16::ZERO; n * d] };
        for i in 0..n {
            let mut v: Vec<f32> = (0..d).map(|j| ((i * 7 + j * 13) % 101) as f32 / 101.0 - 0.5 + if j % 3 == 0 { i as f32 / n as f32 } else { 0.0 }).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter_mut().for_each(|x| *x /= norm);
            f32m.set_row(i, &v);
            f16m.set_row(i, &v);
            let back = f16m.row(i);
            assert!(back.iter().zip(&v).all(|(a, b)| (a - b).abs() <= 1e-3 * b.abs() + 1e-7));
        }
        let cfg = PcaConfig::new(5, true, 0);
        let a = f32m.fit_pca(&cfg).unwrap();
        let b = f16m.fit_pca(&cfg).unwrap();
        for k in 0..5 {
            let rel = (a.eigenvalues[k] - b.eigenvalues[k]).abs() / a.eigenvalues[k];
            assert!(rel < 1e-2, "eigenvalue {k}: {} vs {}", a.eigenvalues[k], b.eigenvalues[k]);
            let cos: f32 = a.components.row(k).iter().zip(b.components.row(k)).map(|(x, y)| x * y).sum();
            assert!(cos.abs() > 0.99, "component {k}: cos {cos}");
        }
        assert_eq!(PooledMatrix::bytes_per_value(10_000, 215_040), 2);
        assert_eq!(PooledMatrix::bytes_per_value(10_000, 10_240), 4);
    }
}
