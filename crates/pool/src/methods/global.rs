//! Global pooling without a codebook: MAC, SPoC and GeM.
//!
//! These reduce `N x C` local descriptors to one C-D vector per dimension:
//! max (MAC, Tolias et al. 2016), mean (SPoC, Babenko & Lempitsky 2015) and
//! the generalised mean (GeM, Radenović et al. 2018), which interpolates
//! between them: p = 1 is SPoC, p → ∞ is MAC.
//!
//! All three were designed for **raw ReLU activations** (non-negative). When
//! the local features are already L2-normalised and PCA-reduced (DELF's 40-D
//! descriptors), components can be negative; then MAC is still the per-dim
//! maximum and SPoC the mean, but GeM's `x^p` is not defined for negative `x`
//! — see [`GemInput`]. Prefer feeding raw activations when available (select
//! with `SelectConfig::normalize = false`). Every function returns an
//! L2-normalised vector; an empty feature set gives the zero vector.

use serde::{Deserialize, Serialize};

use crate::error::{PoolError, Result};
use crate::local::{l2_normalize, LocalFeatures};

/// Lower clamp applied to activations by GeM on non-negative input (as in
/// Radenović et al.'s reference implementation).
pub const GEM_EPS: f32 = 1e-6;

/// How GeM treats the sign of its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum GemInput {
    /// Raw ReLU activations: values are clamped to at least [`GEM_EPS`]
    /// before `x^p` (the standard GeM).
    NonNegative,
    /// Signed features (e.g. PCA-reduced DELF): the signed power
    /// `sign(x)|x|^p` is averaged and the signed `1/p` root taken. With p = 1
    /// this is exactly the mean; for large p it is dominated by the
    /// largest-magnitude value, **not** the maximum, so it no longer
    /// approaches MAC.
    Signed,
}

impl GemInput {
    /// `NonNegative` when every descriptor value is `>= 0`, else `Signed`.
    pub fn detect(f: &LocalFeatures) -> Self {
        if f.desc.iter().all(|&v| v >= 0.0) {
            GemInput::NonNegative
        } else {
            GemInput::Signed
        }
    }
}

/// Maximum activation per dimension (MAC), L2-normalised.
pub fn mac(f: &LocalFeatures) -> Result<Vec<f32>> {
    crate::local::validate(f)?;
    let mut out = vec![0f32; f.dim()];
    if !f.is_empty() {
        out.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
        for r in f.desc.rows() {
            out.iter_mut().zip(r.iter()).for_each(|(o, &x)| *o = o.max(x));
        }
    }
    l2_normalize(&mut out);
    Ok(out)
}

/// Mean activation per dimension (SPoC, without its centre prior),
/// L2-normalised.
pub fn spoc(f: &LocalFeatures) -> Result<Vec<f32>> {
    crate::local::validate(f)?;
    let mut acc = vec![0f64; f.dim()];
    for r in f.desc.rows() {
        acc.iter_mut().zip(r.iter()).for_each(|(a, &x)| *a += f64::from(x));
    }
    let n = f.len().max(1) as f64;
    let mut out: Vec<f32> = acc.iter().map(|&a| (a / n) as f32).collect();
    l2_normalize(&mut out);
    Ok(out)
}

/// Generalised mean `(mean x^p)^(1/p)` per dimension, L2-normalised.
///
/// Computed as `m · (mean (x/m)^p)^(1/p)` with `m` the per-dimension largest
/// magnitude, so large `p` neither overflows nor underflows.
pub fn gem(f: &LocalFeatures, p: f32, input: GemInput) -> Result<Vec<f32>> {
    crate::local::validate(f)?;
    if !(p.is_finite() && p > 0.0) {
        return Err(PoolError::InvalidArgument(format!("GeM exponent p must be positive, got {p}")));
    }
    let p = f64::from(p);
    let c = f.dim();
    let n = f.len();
    let mut out = vec![0f32; c];
    if n == 0 {
        return Ok(out);
    }
    let value = |x: f32| -> f64 {
        match input {
            GemInput::NonNegative => f64::from(x.max(GEM_EPS)),
            GemInput::Signed => f64::from(x),
        }
    };
    let mut scale = vec![0f64; c];
    for r in f.desc.rows() {
        scale.iter_mut().zip(r.iter()).for_each(|(s, &x)| *s = s.max(value(x).abs()));
    }
    let mut acc = vec![0f64; c];
    for r in f.desc.rows() {
        for ((a, &s), &x) in acc.iter_mut().zip(&scale).zip(r.iter()) {
            if s > 0.0 {
                let t = value(x) / s;
                *a += t.signum() * t.abs().powf(p);
            }
        }
    }
    for ((o, &a), &s) in out.iter_mut().zip(&acc).zip(&scale) {
        let m = a / n as f64;
        *o = (s * m.signum() * m.abs().powf(1.0 / p)) as f32;
    }
    l2_normalize(&mut out);
    Ok(out)
}
