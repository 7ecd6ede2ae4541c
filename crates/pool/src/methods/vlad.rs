//! VLAD (Jégou et al. 2010) and its soft-assignment variant (NetVLAD's
//! aggregation, Arandjelović et al. 2016, with a fixed codebook).
//!
//! For each word `c_k` of a `K`-word codebook the residuals `x - c_k` of the
//! descriptors assigned to it are summed, giving `K` blocks of `D` values,
//! stored word-major (`v[k*D .. (k+1)*D]` is word `k`). The SPVP paper only
//! says patches are pooled "in VLAD manner" (citing Jégou 2010) and does not
//! spell out the normalisation, so this crate fixes it, in this order:
//!
//! 1. **residual sum** per word;
//! 2. **intra-normalisation**: each word block scaled to unit L2 norm
//!    (Arandjelović & Zisserman 2013; stops a few bursty words from
//!    dominating);
//! 3. **signed square root** `sign(v)·sqrt(|v|)` on every component (power
//!    normalisation, Jégou et al. 2012);
//! 4. **global L2** normalisation of the whole vector.
//!
//! Each step can be switched off through [`VladNorm`]. Words with no
//! descriptor give a zero block, and an empty feature set gives the zero
//! vector (no NaNs anywhere).

use ndarray::{Array2, ArrayView2, Axis};
use serde::{Deserialize, Serialize};

use crate::error::{shape_err, PoolError, Result};
use vpr_linalg::Codebook;
use crate::local::{l2_normalize, LocalFeatures};
use vpr_linalg::nearest::CHUNK_ROWS;

/// Default soft-assignment sharpness for L2-normalised 40-D descriptors.
///
/// Squared distances between unit vectors lie in `[0, 4]`. With
/// `alpha = 100` a word whose squared distance is 0.01 larger than the
/// nearest one gets e^-1 ≈ 0.37 of its weight, 0.05 larger e^-5 ≈ 0.007:
/// soft only near Voronoi borders, close to hard assignment elsewhere.
/// NetVLAD instead initialises alpha from data so that the runner-up gets on
/// average 1/100 of the nearest word's weight; [`netvlad_alpha`] computes
/// that value for a given codebook and descriptor sample.
pub const DEFAULT_NETVLAD_ALPHA: f32 = 100.0;

/// Which normalisation steps to apply after the residual sums.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VladNorm {
    /// Step 2: L2-normalise each word block.
    pub intra: bool,
    /// Step 3: power normalisation `sign(v)·|v|^alpha`.
    pub power: bool,
    /// Step 4: L2-normalise the whole vector.
    pub l2: bool,
    /// Exponent of the power normalisation (0.5: signed square root). Smaller values flatten
    /// bursts further (Jégou et al. 2012 report 0.2 helps with dense features).
    #[serde(default = "default_alpha")]
    pub alpha: f32,
    /// Residual normalisation (Delhumeau et al. 2013): each residual `x - c_k` is scaled to unit
    /// length before it is summed, so a descriptor counts by its direction only and a burst of
    /// near-identical descriptors (a repeated window, a facade's tiles) cannot dominate a word by
    /// its residuals' size.
    #[serde(default)]
    pub residual: bool,
}

fn default_alpha() -> f32 {
    0.5
}

impl Default for VladNorm {
    /// All steps on (the normalisation VLAD and SPVP use), square root, plain residuals.
    fn default() -> Self {
        Self { intra: true, power: true, l2: true, alpha: 0.5, residual: false }
    }
}

impl VladNorm {
    /// NetVLAD's normalisation: intra-normalisation and global L2, no power
    /// normalisation.
    pub fn netvlad() -> Self {
        Self { power: false, ..Self::default() }
    }

    /// Raw residual sums.
    pub fn none() -> Self {
        Self { intra: false, power: false, l2: false, ..Self::default() }
    }
}

/// Applies steps 2–4 of the module docs to `v` (`k` blocks of `d`).
pub fn normalize_vlad(v: &mut [f32], d: usize, norm: VladNorm) {
    if norm.intra && d > 0 {
        v.chunks_mut(d).for_each(l2_normalize);
    }
    if norm.power {
        if norm.alpha == 0.5 {
            v.iter_mut().for_each(|x| *x = x.signum() * x.abs().sqrt());
        } else {
            v.iter_mut().for_each(|x| *x = x.signum() * x.abs().powf(norm.alpha));
        }
    }
    if norm.l2 {
        l2_normalize(v);
    }
}

pub(crate) fn check_codebook(f: &LocalFeatures, codebook: &Codebook) -> Result<()> {
    crate::local::validate(f)?;
    if f.dim() != codebook.dim() {
        return Err(shape_err("local features vs codebook", format!("dimension {}", codebook.dim()), f.dim()));
    }
    Ok(())
}

/// Adds the residual `x - c_w` of each row `x` of `desc` to block `w` of
/// `out` (`K*D`, word-major), accumulating in f64 via `acc`; with `unit`, each residual is
/// scaled to unit length first (residual normalisation).
pub(crate) fn add_residuals(desc: ArrayView2<f32>, words: &[u32], codebook: &Codebook, acc: &mut [f64], unit: bool) {
    add_weighted_residuals(desc, words, &[], codebook, acc, unit)
}

/// [`add_residuals`] with residual `i` scaled by `weights[i]` (all 1 when `weights` is empty).
pub(crate) fn add_weighted_residuals(desc: ArrayView2<f32>, words: &[u32], weights: &[f64], codebook: &Codebook, acc: &mut [f64], unit: bool) {
    let d = codebook.dim();
    let mut r = vec![0f64; d];
    for (i, (row, &w)) in desc.rows().into_iter().zip(words).enumerate() {
        let w = w as usize;
        let c = codebook.centroids.row(w);
        for ((ri, &x), &cv) in r.iter_mut().zip(row.iter()).zip(c.iter()) {
            *ri = f64::from(x - cv);
        }
        let scale = if unit {
            let n = r.iter().map(|v| v * v).sum::<f64>().sqrt();
            if n > 1e-12 { 1.0 / n } else { 0.0 }
        } else {
            1.0
        } * weights.get(i).copied().unwrap_or(1.0);
        for (a, ri) in acc[w * d..(w + 1) * d].iter_mut().zip(&r) {
            *a += ri * scale;
        }
    }
}

/// VLAD of `f` against `codebook` (dimension `K·D`).
pub fn vlad(f: &LocalFeatures, codebook: &Codebook, norm: VladNorm) -> Result<Vec<f32>> {
    check_codebook(f, codebook)?;
    let (k, d) = (codebook.k(), codebook.dim());
    let mut acc = vec![0f64; k * d];
    if !f.is_empty() {
        let words = codebook.assign(f.desc.view())?;
        add_residuals(f.desc.view(), &words, codebook, &mut acc, norm.residual);
    }
    let mut v: Vec<f32> = acc.iter().map(|&a| a as f32).collect();
    normalize_vlad(&mut v, d, norm);
    Ok(v)
}

/// Soft-assignment weights `a_k(x) = softmax_k(-alpha ||x - c_k||²)` for the
/// rows of `x` (`n x K`), computed stably (shifted by the nearest distance).
fn soft_assign(x: ArrayView2<f32>, codebook: &Codebook, alpha: f32) -> Array2<f32> {
    let csq: Vec<f32> = codebook.centroids.rows().into_iter().map(|c| c.dot(&c)).collect();
    let mut a = x.dot(&codebook.centroids.t());
    for (row, mut arow) in x.rows().into_iter().zip(a.rows_mut()) {
        let xsq = row.dot(&row);
        arow.iter_mut().zip(&csq).for_each(|(v, &c)| *v = (xsq - 2.0 * *v + c).max(0.0));
        let dmin = arow.iter().copied().fold(f32::INFINITY, f32::min);
        arow.mapv_inplace(|dist| (-(alpha * (dist - dmin))).exp());
        let s: f32 = arow.sum();
        arow.mapv_inplace(|v| v / s);
    }
    a
}

/// NetVLAD-style VLAD with soft assignment to a fixed codebook:
/// `V_k = Σ_i a_k(x_i) (x_i - c_k)` with `a_k` the softmax of
/// `-alpha ||x - c_k||²` (default [`DEFAULT_NETVLAD_ALPHA`]), then `norm`
/// (NetVLAD itself uses [`VladNorm::netvlad`]).
pub fn netvlad_soft(f: &LocalFeatures, codebook: &Codebook, alpha: f32, norm: VladNorm) -> Result<Vec<f32>> {
    check_codebook(f, codebook)?;
    if !(alpha.is_finite() && alpha > 0.0) {
        return Err(PoolError::InvalidArgument(format!("soft-assignment alpha must be positive, got {alpha}")));
    }
    let (k, d) = (codebook.k(), codebook.dim());
    // V = A^T X - diag(Σ_i a_ik) C, accumulated over row blocks.
    let mut ax = Array2::<f32>::zeros((k, d));
    let mut mass = vec![0f32; k];
    for blk in f.desc.axis_chunks_iter(Axis(0), CHUNK_ROWS) {
        let a = soft_assign(blk, codebook, alpha);
        ax += &a.t().dot(&blk);
        for arow in a.rows() {
            mass.iter_mut().zip(arow.iter()).for_each(|(m, &v)| *m += v);
        }
    }
    let mut v = vec![0f32; k * d];
    for (w, block) in v.chunks_mut(d).enumerate() {
        let c = codebook.centroids.row(w);
        for ((o, &s), &cv) in block.iter_mut().zip(ax.row(w).iter()).zip(c.iter()) {
            *o = s - mass[w] * cv;
        }
    }
    normalize_vlad(&mut v, d, norm);
    Ok(v)
}

/// NetVLAD's data-driven alpha: `ln(100) / mean(d₂ - d₁)`, where `d₁`, `d₂`
/// are the squared distances of each row of `x` to its nearest and second
/// nearest word, so the nearest word gets ~100x the weight of the runner-up
/// on average. Needs `K >= 2` and at least one row.
pub fn netvlad_alpha(x: ArrayView2<f32>, codebook: &Codebook) -> Result<f32> {
    if codebook.k() < 2 {
        return Err(PoolError::InvalidArgument("alpha estimation needs at least two words".into()));
    }
    if x.ncols() != codebook.dim() {
        return Err(shape_err("netvlad_alpha", format!("{} columns", codebook.dim()), x.ncols()));
    }
    if x.nrows() == 0 {
        return Err(PoolError::InvalidArgument("alpha estimation needs at least one descriptor".into()));
    }
    let csq: Vec<f32> = codebook.centroids.rows().into_iter().map(|c| c.dot(&c)).collect();
    let mut gap_sum = 0f64;
    for blk in x.axis_chunks_iter(Axis(0), CHUNK_ROWS) {
        let dots = blk.dot(&codebook.centroids.t());
        for (row, drow) in blk.rows().into_iter().zip(dots.rows()) {
            let xsq = row.dot(&row);
            let (mut d1, mut d2) = (f32::INFINITY, f32::INFINITY);
            for (&dt, &c) in drow.iter().zip(&csq) {
                let dist = (xsq - 2.0 * dt + c).max(0.0);
                if dist < d1 {
                    d2 = d1;
                    d1 = dist;
                } else if dist < d2 {
                    d2 = dist;
                }
            }
            gap_sum += f64::from(d2 - d1);
        }
    }
    let gap = gap_sum / x.nrows() as f64;
    if gap <= 0.0 {
        return Err(PoolError::InvalidArgument("descriptors are equidistant to their two nearest words".into()));
    }
    Ok((100f64.ln() / gap) as f32)
}
