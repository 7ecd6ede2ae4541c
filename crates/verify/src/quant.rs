//! Compact storage of database descriptors: f16, or 8-bit codes with a per-vector or a global
//! scale.
//!
//! Accuracy (measured by `tests/matching.rs::quantisation_accuracy` and the `bench_verify`
//! example on 64-D unit vectors; see the crate README for the numbers on this machine):
//!
//! * f16 (2 bytes / value): relative rounding error <= 2^-11 per component; the inner product of
//!   two unit vectors is off by ~1e-4 at most, far below the gaps the ratio test acts on, so
//!   the mutual/ratio matches are practically identical to f32.
//! * i8, per-vector scale (1 byte / value + 4 bytes / vector): `code = round(x / s)`,
//!   `s = max|x| / 127`. The rounding error is uniform in `[-s/2, s/2]` per component, so the
//!   inner product with a unit query has a standard deviation of about `s / sqrt(12)`
//!   (~1e-3 for 64-D unit vectors whose largest component is ~0.4): a few matches whose ratio
//!   sits right at the threshold flip, nothing more.
//! * i8, global scale (1 byte / value): `s = max over all vectors of max|x| / 127`; vectors with
//!   a small largest component lose precision, so errors are ~1.5-2x those of the per-vector
//!   scale.

use half::f16;
use ndarray::{Array2, ArrayView2};

/// f32 -> f16, element-wise (round to nearest even).
pub fn to_f16(x: ArrayView2<f32>) -> Array2<f16> {
    x.mapv(f16::from_f32)
}

/// Where the scale of 8-bit codes comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum I8Scale {
    /// One scale per vector (its largest magnitude / 127).
    PerVector,
    /// One scale for the whole set (the largest magnitude of all / 127).
    Global,
}

/// Descriptors as 8-bit codes: `x[i][k] ~ codes[i][k] * scale(i)`.
#[derive(Clone, Debug, PartialEq)]
pub struct QuantizedI8 {
    /// (N, D) codes in [-127, 127].
    pub codes: Array2<i8>,
    /// One value (global scale) or one per row.
    pub scales: Vec<f32>,
}

impl QuantizedI8 {
    /// Scale of row `i`.
    #[inline]
    pub fn scale_of(&self, i: usize) -> f32 {
        if self.scales.len() == 1 {
            self.scales[0]
        } else {
            self.scales[i]
        }
    }

    /// Back to f32.
    pub fn dequantize(&self) -> Array2<f32> {
        let mut out = Array2::zeros(self.codes.dim());
        for (i, (row, mut o)) in self.codes.rows().into_iter().zip(out.rows_mut()).enumerate() {
            let s = self.scale_of(i);
            o.iter_mut().zip(row).for_each(|(o, &c)| *o = c as f32 * s);
        }
        out
    }
}

/// `x` rounded to the nearest integer (ties to even) and clamped to [-127, 127], without a
/// libm call (`f32::round` is a function call on baseline x86-64): adding and subtracting
/// 1.5 * 2^23 leaves the rounded value, and the conversion is exact. Vectorises.
#[inline(always)]
pub fn round_code(x: f32) -> i8 {
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-127.0, 127.0);
    ((x + MAGIC) - MAGIC) as i32 as i8
}

/// f32 -> 8-bit codes with the chosen scale policy. All-zero rows get scale 1 (codes 0).
pub fn quantize_i8(x: ArrayView2<f32>, mode: I8Scale) -> QuantizedI8 {
    let row_max: Vec<f32> = x.rows().into_iter().map(|r| r.iter().fold(0.0f32, |m, v| m.max(v.abs()))).collect();
    let scales: Vec<f32> = match mode {
        I8Scale::PerVector => row_max.iter().map(|&m| if m > 0.0 { m / 127.0 } else { 1.0 }).collect(),
        I8Scale::Global => {
            let m = row_max.iter().copied().fold(0.0f32, f32::max);
            vec![if m > 0.0 { m / 127.0 } else { 1.0 }]
        }
    };
    let mut codes = Array2::<i8>::zeros(x.dim());
    for (i, (row, mut c)) in x.rows().into_iter().zip(codes.rows_mut()).enumerate() {
        let inv = 1.0 / if scales.len() == 1 { scales[0] } else { scales[i] };
        c.iter_mut().zip(row).for_each(|(c, &v)| *c = round_code(v * inv));
    }
    QuantizedI8 { codes, scales }
}

/// A candidate image's descriptors in one of the storage formats.
#[derive(Clone, Debug, PartialEq)]
pub enum DbDescriptors {
    F32(Array2<f32>),
    F16(Array2<f16>),
    I8(QuantizedI8),
}

impl DbDescriptors {
    /// Number of descriptors.
    pub fn len(&self) -> usize {
        match self {
            DbDescriptors::F32(a) => a.nrows(),
            DbDescriptors::F16(a) => a.nrows(),
            DbDescriptors::I8(q) => q.codes.nrows(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        match self {
            DbDescriptors::F32(a) => a.ncols(),
            DbDescriptors::F16(a) => a.ncols(),
            DbDescriptors::I8(q) => q.codes.ncols(),
        }
    }
    /// Storage size of the descriptors in bytes.
    pub fn bytes(&self) -> usize {
        match self {
            DbDescriptors::F32(a) => a.len() * 4,
            DbDescriptors::F16(a) => a.len() * 2,
            DbDescriptors::I8(q) => q.codes.len() + q.scales.len() * 4,
        }
    }
    /// Row-major f32 copy into `out` (resized to len * dim).
    pub fn to_f32_into(&self, out: &mut Vec<f32>) {
        let (n, d) = (self.len(), self.dim());
        out.clear();
        out.resize(n * d, 0.0);
        match self {
            DbDescriptors::F32(a) => match a.as_slice() {
                Some(s) => out.copy_from_slice(s),
                None => out.iter_mut().zip(a.iter()).for_each(|(o, &v)| *o = v),
            },
            DbDescriptors::F16(a) => match a.as_slice() {
                Some(s) => {
                    use half::slice::HalfFloatSliceExt;
                    s.convert_to_f32_slice(out);
                }
                None => out.iter_mut().zip(a.iter()).for_each(|(o, &v)| *o = v.to_f32()),
            },
            DbDescriptors::I8(q) => {
                for (i, (row, o)) in q.codes.rows().into_iter().zip(out.chunks_exact_mut(d.max(1))).enumerate() {
                    let s = q.scale_of(i);
                    o.iter_mut().zip(row).for_each(|(o, &c)| *o = c as f32 * s);
                }
            }
        }
    }
    /// True when every stored value is finite.
    pub fn is_finite(&self) -> bool {
        match self {
            DbDescriptors::F32(a) => match a.as_slice() {
                Some(s) => s.iter().fold(true, |ok, v| ok & v.is_finite()),
                None => a.iter().all(|v| v.is_finite()),
            },
            // Exponent bits all ones = infinity or NaN.
            DbDescriptors::F16(a) => match a.as_slice() {
                Some(s) => s.iter().fold(true, |ok, v| ok & (v.to_bits() & 0x7c00 != 0x7c00)),
                None => a.iter().all(|v| v.is_finite()),
            },
            DbDescriptors::I8(q) => q.scales.iter().all(|v| v.is_finite()),
        }
    }
}

/// Scale every row to unit L2 norm in place (rows with norm < 1e-12 are left as they are).
/// Matching assumes unit descriptors: apply this to raw EfficientNet activations or to
/// PCA-reduced descriptors before matching / storing.
pub fn l2_normalize_rows(x: &mut Array2<f32>) {
    for mut r in x.rows_mut() {
        let n = r.dot(&r).sqrt();
        if n > 1e-12 {
            r.mapv_inplace(|v| v / n);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn i8_roundtrip_error_is_bounded() {
        let x = Array2::from_shape_fn((3, 8), |(i, k)| ((i * 8 + k) as f32 * 0.37).sin() * (i + 1) as f32);
        for mode in [I8Scale::PerVector, I8Scale::Global] {
            let q = quantize_i8(x.view(), mode);
            let y = q.dequantize();
            for i in 0..3 {
                let s = q.scale_of(i);
                for k in 0..8 {
                    assert!((x[[i, k]] - y[[i, k]]).abs() <= 0.5 * s + 1e-6);
                }
            }
        }
        let z = quantize_i8(Array2::<f32>::zeros((2, 4)).view(), I8Scale::PerVector);
        assert!(z.dequantize().iter().all(|&v| v == 0.0));
    }

    #[test]
    fn to_f32_matches_each_format() {
        let x = Array2::from_shape_fn((4, 5), |(i, k)| (i as f32 - k as f32) * 0.1);
        let mut buf = Vec::new();
        DbDescriptors::F16(to_f16(x.view())).to_f32_into(&mut buf);
        assert!(buf.iter().zip(x.iter()).all(|(a, b)| (a - b).abs() < 1e-3));
        DbDescriptors::I8(quantize_i8(x.view(), I8Scale::PerVector)).to_f32_into(&mut buf);
        assert!(buf.iter().zip(x.iter()).all(|(a, b)| (a - b).abs() < 0.01));
    }
}
