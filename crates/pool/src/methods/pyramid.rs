//! Spatial pyramids of VLADs: SPVP (ordered, the paper's method) and MOP
//! (orderless, Gong et al. 2014).
//!
//! A pyramid level `g` splits the image area into a `g x g` grid of equal
//! patches; a descriptor at pixel `(x, y)` of a `w x h` image falls into
//! column `floor(x·g/w)` and row `floor(y·g/h)` (clamped into the grid, so
//! cell centres that overhang the image edge by less than a stride still
//! count). The paper's pyramid is levels `[1, 2, 4]` on a 640x640 image:
//! the whole image, four 320x320 and sixteen 160x160 patches, all pooled
//! from **one** pass of the network.
//!
//! Every patch gets its own VLAD against the shared codebook, normalised
//! exactly like a whole-image VLAD (the steps of [`normalize_vlad`]).
//!
//! * **SPVP** concatenates the patch VLADs in a fixed order — level by level
//!   as given, patches row-major within a level — so comparing two SPVP
//!   vectors compares image to image *and* patch to patch at the same place:
//!   spatial layout matters. A patch with no descriptor contributes a zero
//!   block (it then neither matches nor penalises anything), and the
//!   concatenation is L2-normalised at the end. Because every non-empty
//!   block has unit norm before that, each patch weighs the same: with
//!   `[1, 2, 4]` the 16 finest patches carry 16/21 of the similarity.
//! * **MOP** aggregates the patch VLADs of each level orderlessly (sum by
//!   default, or element-wise max), L2-normalises each level, concatenates the
//!   levels and L2-normalises. Permuting patches within a level does not
//!   change it. (Gong et al. use a 4096-D CNN activation for the whole image
//!   and VLAD only at finer levels; as in the SPVP paper's comparison, VLAD is
//!   used at every level here.)
//!
//! # Dimensions
//!
//! With `K` words of dimension `D`, one VLAD has `K·D` values and a pyramid
//! with levels `g_1..g_L` has `P = Σ g_i²` patches. For the paper's codebook
//! (K = 256 DELF words, D = 40):
//!
//! | configuration                              | patches | dimension |
//! |--------------------------------------------|--------:|----------:|
//! | VLAD = SPVP `[1]`                          | 1       | 10 240    |
//! | SPVP `[1, 2]`                              | 5       | 51 200    |
//! | SPVP `[1, 2, 4]` (paper's pyramid)         | 21      | 215 040   |
//! | SPVP `[1, 2, 4]` + PCA per patch to 256    | 21      | 5 376     |
//! | … to 512 / 1024 / 2048                     | 21      | 10 752 / 21 504 / 43 008 |
//! | MOP `[1, 2, 4]`                            | 3 levels| 30 720    |
//! | one PCA over the whole SPVP vector         | —       | its output size |
//!
//! The paper reports a final length of **51 200** for SPVP. That is
//! 5 × 10 240 = 5 × 256 × 40: un-reduced VLADs of the whole image plus the
//! 2x2 grid, i.e. levels `[1, 2]`. It matches neither the three-level
//! pyramid the method section describes (215 040 raw) nor 21 patches reduced
//! to any of the listed PCA sizes (5 376 … 43 008), so the reported experiments
//! most likely used two levels without PCA (the paper's text itself says PCA is future
//! work there: "we believe this drawback can be resolved when combining our
//! approach with dimension reduction techniques like PCA").

use ndarray::ArrayView2;
use serde::{Deserialize, Serialize};

use crate::error::{shape_err, PoolError, Result};
use vpr_linalg::Codebook;
use crate::local::{l2_normalize, LocalFeatures};
use crate::methods::vlad::{add_residuals, add_weighted_residuals, check_codebook, normalize_vlad, VladNorm};
use vpr_linalg::pca::{Pca, PcaConfig};

/// The paper's pyramid: 1x1, 2x2 and 4x4 grids.
pub const DEFAULT_LEVELS: [usize; 3] = [1, 2, 4];

/// Block layout of a pyramid of VLADs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PyramidLayout {
    /// Grid size of each level, in concatenation order.
    pub levels: Vec<usize>,
    /// Codebook size `K`.
    pub k: usize,
    /// Descriptor dimension `D`.
    pub d: usize,
}

impl PyramidLayout {
    /// Checks that there is at least one level, all grids are at least 1x1 and
    /// `K`, `D` are positive.
    pub fn new(levels: &[usize], k: usize, d: usize) -> Result<Self> {
        check_levels(levels)?;
        if k == 0 || d == 0 {
            return Err(PoolError::InvalidArgument(format!("pyramid needs K, D >= 1, got K = {k}, D = {d}")));
        }
        Ok(Self { levels: levels.to_vec(), k, d })
    }

    /// Total number of patches `Σ g²`.
    pub fn n_patches(&self) -> usize {
        self.levels.iter().map(|g| g * g).sum()
    }

    /// Values per patch (`K·D`).
    pub fn block_dim(&self) -> usize {
        self.k * self.d
    }

    /// Length of the SPVP vector (`n_patches · K · D`).
    pub fn dim(&self) -> usize {
        self.n_patches() * self.block_dim()
    }

    /// `(level index, row, col)` of patch number `p` in concatenation order.
    pub fn patch_position(&self, p: usize) -> Option<(usize, usize, usize)> {
        let mut first = 0;
        for (li, &g) in self.levels.iter().enumerate() {
            if p < first + g * g {
                let local = p - first;
                return Some((li, local / g, local % g));
            }
            first += g * g;
        }
        None
    }
}

fn check_levels(levels: &[usize]) -> Result<()> {
    if levels.is_empty() || levels.contains(&0) {
        return Err(PoolError::InvalidArgument(format!(
            "pyramid levels must be a non-empty list of grid sizes >= 1, got {levels:?}"
        )));
    }
    Ok(())
}

/// Index (row-major) of the patch of a `g x g` grid over a `w x h` image that
/// contains pixel `(x, y)`.
pub fn patch_index(x: f32, y: f32, image_size: (u32, u32), g: usize) -> usize {
    let cell = |v: f32, extent: u32| -> usize {
        let t = (v / extent as f32 * g as f32).floor();
        if t <= 0.0 {
            0
        } else {
            (t as usize).min(g - 1)
        }
    };
    cell(y, image_size.1) * g + cell(x, image_size.0)
}

/// Normalised VLAD of every patch in layout order; `None` for patches that
/// contain no descriptor.
pub fn patch_vlads(f: &LocalFeatures, codebook: &Codebook, levels: &[usize], norm: VladNorm) -> Result<Vec<Option<Vec<f32>>>> {
    check_codebook(f, codebook)?;
    let layout = PyramidLayout::new(levels, codebook.k(), codebook.dim())?;
    let bd = layout.block_dim();
    let words = if f.is_empty() { Vec::new() } else { codebook.assign(f.desc.view())? };
    let mut out = Vec::with_capacity(layout.n_patches());
    for &g in &layout.levels {
        let mut members: Vec<Vec<usize>> = vec![Vec::new(); g * g];
        for (i, p) in f.xy.rows().into_iter().enumerate() {
            members[patch_index(p[0], p[1], f.image_size, g)].push(i);
        }
        for m in members {
            if m.is_empty() {
                out.push(None);
                continue;
            }
            let desc = f.desc.select(ndarray::Axis(0), &m);
            let w: Vec<u32> = m.iter().map(|&i| words[i]).collect();
            let mut acc = vec![0f64; bd];
            add_residuals(desc.view(), &w, codebook, &mut acc, norm.residual);
            let mut v: Vec<f32> = acc.iter().map(|&a| a as f32).collect();
            normalize_vlad(&mut v, layout.d, norm);
            out.push(Some(v));
        }
    }
    Ok(out)
}

/// The patches of a `g x g` grid over a `w x h` image that pixel `(x, y)` votes for, with
/// bilinear weights summing to 1: the four patches whose centres surround it (fewer at the image
/// border, where the outer patches take the whole weight).
pub fn soft_patches(x: f32, y: f32, image_size: (u32, u32), g: usize) -> Vec<(usize, f64)> {
    let axis = |v: f32, extent: u32| -> [(usize, f64); 2] {
        // Continuous cell coordinate whose integers are patch centres.
        let t = f64::from(v) / f64::from(extent.max(1)) * g as f64 - 0.5;
        let i0 = t.floor();
        let frac = t - i0;
        let clamp = |i: f64| i.max(0.0).min((g - 1) as f64) as usize;
        [(clamp(i0), 1.0 - frac), (clamp(i0 + 1.0), frac)]
    };
    let (ys, xs) = (axis(y, image_size.1), axis(x, image_size.0));
    let mut out: Vec<(usize, f64)> = Vec::with_capacity(4);
    for (r, wr) in ys {
        for (c, wc) in xs {
            let (p, w) = (r * g + c, wr * wc);
            if w <= 0.0 {
                continue;
            }
            match out.iter_mut().find(|(q, _)| *q == p) {
                Some(e) => e.1 += w,
                None => out.push((p, w)),
            }
        }
    }
    out
}

/// [`patch_vlads`] with soft spatial assignment ([`soft_patches`]) on every grid finer than
/// 1x1: each feature's residual is added to each of its patches times its weight.
pub fn soft_patch_vlads(f: &LocalFeatures, codebook: &Codebook, levels: &[usize], norm: VladNorm) -> Result<Vec<Option<Vec<f32>>>> {
    check_codebook(f, codebook)?;
    let layout = PyramidLayout::new(levels, codebook.k(), codebook.dim())?;
    let bd = layout.block_dim();
    let words = if f.is_empty() { Vec::new() } else { codebook.assign(f.desc.view())? };
    let mut out = Vec::with_capacity(layout.n_patches());
    for &g in &layout.levels {
        let mut members: Vec<(Vec<usize>, Vec<f64>)> = vec![(Vec::new(), Vec::new()); g * g];
        for (i, p) in f.xy.rows().into_iter().enumerate() {
            for (cell, w) in soft_patches(p[0], p[1], f.image_size, g) {
                members[cell].0.push(i);
                members[cell].1.push(w);
            }
        }
        for (m, w) in members {
            if m.is_empty() {
                out.push(None);
                continue;
            }
            let desc = f.desc.select(ndarray::Axis(0), &m);
            let words: Vec<u32> = m.iter().map(|&i| words[i]).collect();
            let mut acc = vec![0f64; bd];
            add_weighted_residuals(desc.view(), &words, &w, codebook, &mut acc, norm.residual);
            let mut v: Vec<f32> = acc.iter().map(|&a| a as f32).collect();
            normalize_vlad(&mut v, layout.d, norm);
            out.push(Some(v));
        }
    }
    Ok(out)
}

/// How much each pyramid level weighs in the SPVP similarity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LevelWeights {
    /// Every non-empty patch block has unit norm, so a `g x g` level carries `g²` of the energy:
    /// with `[1, 2, 4]` the 16 finest patches hold 16/21 of the similarity (the paper's
    /// concatenation as written).
    Patch,
    /// Blocks of a `g x g` level are scaled by `1/g`, so every level carries the same energy:
    /// the whole image counts as much as all its 4x4 patches together.
    Equal,
    /// One weight per level, multiplying its unit blocks.
    Custom(Vec<f32>),
}

impl LevelWeights {
    /// The factor for the blocks of level `i` (grid `g`).
    pub fn factor(&self, i: usize, g: usize) -> f32 {
        match self {
            LevelWeights::Patch => 1.0,
            LevelWeights::Equal => 1.0 / g as f32,
            LevelWeights::Custom(w) => w.get(i).copied().unwrap_or(1.0),
        }
    }
}

/// Parameters of [`spvp`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpvpConfig {
    /// Grid sizes, in concatenation order (default `[1, 2, 4]`).
    pub levels: Vec<usize>,
    /// Normalisation of each patch VLAD (default: all steps).
    pub norm: VladNorm,
    /// Weight of each level (default: [`LevelWeights::Patch`]).
    pub weights: LevelWeights,
    /// L2-normalise the concatenation (default `true`).
    pub final_l2: bool,
    /// Bilinear (soft) assignment of features to the patches of each grid finer than 1x1
    /// (default `false`: each feature votes for the one patch that contains it).
    #[serde(default)]
    pub soft: bool,
}

impl Default for SpvpConfig {
    fn default() -> Self {
        Self { levels: DEFAULT_LEVELS.to_vec(), norm: VladNorm::default(), weights: LevelWeights::Patch, final_l2: true, soft: false }
    }
}

impl SpvpConfig {
    /// Default normalisation with the given levels.
    pub fn with_levels(levels: &[usize]) -> Self {
        Self { levels: levels.to_vec(), ..Self::default() }
    }
}

/// Spatial Pyramid VLAD Pooling: ordered concatenation of patch VLADs (see
/// the module docs), length `PyramidLayout::dim()`.
pub fn spvp(f: &LocalFeatures, codebook: &Codebook, cfg: &SpvpConfig) -> Result<Vec<f32>> {
    let blocks = if cfg.soft { soft_patch_vlads(f, codebook, &cfg.levels, cfg.norm)? } else { patch_vlads(f, codebook, &cfg.levels, cfg.norm)? };
    let bd = codebook.k() * codebook.dim();
    let mut out = Vec::with_capacity(blocks.len() * bd);
    let mut blocks = blocks.into_iter();
    for (i, &g) in cfg.levels.iter().enumerate() {
        let w = cfg.weights.factor(i, g);
        for b in blocks.by_ref().take(g * g) {
            match b {
                Some(v) if w == 1.0 => out.extend_from_slice(&v),
                Some(v) => out.extend(v.iter().map(|x| x * w)),
                None => out.resize(out.len() + bd, 0.0),
            }
        }
    }
    if cfg.final_l2 {
        l2_normalize(&mut out);
    }
    Ok(out)
}

/// How MOP combines the patch VLADs of one level.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum MopAggregate {
    /// Element-wise sum of the normalised patch VLADs.
    Sum,
    /// Element-wise maximum of the normalised patch VLADs.
    Max,
}

/// Parameters of [`mop`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MopConfig {
    /// Grid sizes (default `[1, 2, 4]`).
    pub levels: Vec<usize>,
    /// Normalisation of each patch VLAD (default: all steps).
    pub norm: VladNorm,
    /// Within-level aggregation (default sum).
    pub aggregate: MopAggregate,
}

impl Default for MopConfig {
    fn default() -> Self {
        Self { levels: DEFAULT_LEVELS.to_vec(), norm: VladNorm::default(), aggregate: MopAggregate::Sum }
    }
}

impl MopConfig {
    /// Default normalisation and sum aggregation with the given levels.
    pub fn with_levels(levels: &[usize]) -> Self {
        Self { levels: levels.to_vec(), ..Self::default() }
    }
}

/// Multi-scale orderless pooling: one orderless aggregate of the patch VLADs
/// per level, concatenated (length `levels.len() · K · D`).
pub fn mop(f: &LocalFeatures, codebook: &Codebook, cfg: &MopConfig) -> Result<Vec<f32>> {
    let blocks = patch_vlads(f, codebook, &cfg.levels, cfg.norm)?;
    let bd = codebook.k() * codebook.dim();
    let mut out = Vec::with_capacity(cfg.levels.len() * bd);
    let mut blocks = blocks.into_iter();
    for &g in &cfg.levels {
        let mut level: Option<Vec<f32>> = None;
        for b in blocks.by_ref().take(g * g).flatten() {
            level = Some(match level {
                None => b,
                Some(mut acc) => {
                    match cfg.aggregate {
                        MopAggregate::Sum => acc.iter_mut().zip(&b).for_each(|(a, v)| *a += v),
                        MopAggregate::Max => acc.iter_mut().zip(&b).for_each(|(a, v)| *a = a.max(*v)),
                    }
                    acc
                }
            });
        }
        let mut level = level.unwrap_or_else(|| vec![0.0; bd]);
        l2_normalize(&mut level);
        out.extend_from_slice(&level);
    }
    l2_normalize(&mut out);
    Ok(out)
}

/// Dimensionality reduction of SPVP vectors patch by patch.
///
/// The paper "train\[s\] the PCA on top of all VLAD vectors to reduce the
/// dimensionality of these vectors" to 256–2048: either one PCA shared by all
/// patches ([`SpvpPca::fit_shared`], trained on every non-empty patch block)
/// or one per patch position ([`SpvpPca::fit_per_patch`]). Applying it
/// re-normalises each non-empty block to unit length (undoing SPVP's global
/// L2, so blocks look like the training blocks), projects it, L2-normalises
/// the projected block, keeps empty patches as zero blocks, and
/// L2-normalises the concatenation: output length `n_patches · d_out`.
/// For one PCA over the whole vector instead, use [`Pca`] directly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpvpPca {
    /// Layout of the input vectors.
    pub layout: PyramidLayout,
    /// The projection(s).
    pub projection: SpvpProjection,
}

/// One shared projection, or one per patch position.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum SpvpProjection {
    /// The same PCA for every patch (stored once: a 2048 x 10 240 PCA is
    /// 84 MB).
    Shared(Pca),
    /// One PCA per patch, in layout order.
    PerPatch(Vec<Pca>),
}

impl SpvpPca {
    fn check_width(layout: &PyramidLayout, vectors: &ArrayView2<f32>) -> Result<()> {
        if vectors.ncols() != layout.dim() {
            return Err(shape_err("SPVP PCA training vectors", format!("{} columns", layout.dim()), vectors.ncols()));
        }
        Ok(())
    }

    /// Non-empty blocks of patch `p` (or of all patches when `p` is `None`)
    /// as unit-norm rows; `block(i, q)` is patch `q`'s block of vector `i` of `n`.
    fn training_rows(layout: &PyramidLayout, n: usize, block: &dyn Fn(usize, usize) -> Vec<f32>, p: Option<usize>) -> Result<ndarray::Array2<f32>> {
        let bd = layout.block_dim();
        let mut rows: Vec<f32> = Vec::new();
        let mut kept = 0;
        for i in 0..n {
            for q in 0..layout.n_patches() {
                if p.is_some_and(|p| p != q) {
                    continue;
                }
                let mut b = block(i, q);
                if b.iter().any(|&x| x != 0.0) {
                    l2_normalize(&mut b);
                    rows.extend_from_slice(&b);
                    kept += 1;
                }
            }
        }
        ndarray::Array2::from_shape_vec((kept, bd), rows)
            .map_err(|e| PoolError::InvalidArgument(format!("internal: packing PCA training rows: {e}")))
    }

    fn view_blocks<'a>(layout: &'a PyramidLayout, vectors: ArrayView2<'a, f32>) -> impl Fn(usize, usize) -> Vec<f32> + 'a {
        let bd = layout.block_dim();
        move |i, q| vectors.row(i).iter().skip(q * bd).take(bd).copied().collect()
    }

    /// One PCA trained on the non-empty blocks of all patches of `vectors`
    /// (rows are SPVP vectors with the given layout).
    pub fn fit_shared(vectors: ArrayView2<f32>, layout: &PyramidLayout, cfg: &PcaConfig) -> Result<Self> {
        Self::check_width(layout, &vectors)?;
        let rows = Self::training_rows(layout, vectors.nrows(), &Self::view_blocks(layout, vectors), None)?;
        let pca = Pca::fit_with(rows.view(), cfg)?;
        Self::new(layout.clone(), SpvpProjection::Shared(pca))
    }

    /// One PCA per patch position, each trained on that patch's non-empty
    /// blocks.
    pub fn fit_per_patch(vectors: ArrayView2<f32>, layout: &PyramidLayout, cfg: &PcaConfig) -> Result<Self> {
        Self::check_width(layout, &vectors)?;
        Self::fit_per_patch_blocks(vectors.nrows(), layout, cfg, &Self::view_blocks(layout, vectors))
    }

    /// [`SpvpPca::fit_per_patch`] over `n` vectors given block by block (`block(i, q)`: patch
    /// `q` of vector `i`), so a caller holding them compactly (f16) never builds them as f32.
    pub fn fit_per_patch_blocks(n: usize, layout: &PyramidLayout, cfg: &PcaConfig, block: &dyn Fn(usize, usize) -> Vec<f32>) -> Result<Self> {
        let pcas = (0..layout.n_patches())
            .map(|p| {
                let rows = Self::training_rows(layout, n, block, Some(p))?;
                let cfg = PcaConfig { n_components: cfg.n_components.min(rows.nrows().saturating_sub(1).max(1)), ..cfg.clone() };
                Pca::fit_with(rows.view(), &cfg).map_err(|e| PoolError::InvalidArgument(format!("patch {p}: {e}")))
            })
            .collect::<Result<Vec<_>>>()?;
        Self::new(layout.clone(), SpvpProjection::PerPatch(pcas))
    }

    /// Wraps existing projections, checking they fit the layout.
    pub fn new(layout: PyramidLayout, projection: SpvpProjection) -> Result<Self> {
        let pcas: Vec<&Pca> = match &projection {
            SpvpProjection::Shared(p) => vec![p],
            SpvpProjection::PerPatch(ps) => {
                if ps.len() != layout.n_patches() {
                    return Err(shape_err("SpvpPca per-patch projections", layout.n_patches(), ps.len()));
                }
                ps.iter().collect()
            }
        };
        if let Some(p) = pcas.iter().find(|p| p.dim_in() != layout.block_dim()) {
            return Err(shape_err("SpvpPca projection input", layout.block_dim(), p.dim_in()));
        }
        Ok(Self { layout, projection })
    }

    /// The projection of patch `p`.
    pub fn pca_for(&self, p: usize) -> Option<&Pca> {
        match &self.projection {
            SpvpProjection::Shared(pca) => (p < self.layout.n_patches()).then_some(pca),
            SpvpProjection::PerPatch(ps) => ps.get(p),
        }
    }

    /// Output length `Σ_p d_out(p)`.
    pub fn output_dim(&self) -> usize {
        (0..self.layout.n_patches()).filter_map(|p| self.pca_for(p)).map(Pca::dim_out).sum()
    }

    /// Reduces one SPVP vector (see the type docs).
    pub fn apply(&self, v: &[f32]) -> Result<Vec<f32>> {
        if v.len() != self.layout.dim() {
            return Err(shape_err("SpvpPca::apply", format!("length {}", self.layout.dim()), v.len()));
        }
        let bd = self.layout.block_dim();
        let mut out = Vec::with_capacity(self.output_dim());
        for (p, block) in v.chunks(bd).enumerate() {
            let pca = self
                .pca_for(p)
                .ok_or_else(|| PoolError::InvalidArgument(format!("no projection for patch {p}")))?;
            if block.iter().all(|&x| x == 0.0) {
                out.resize(out.len() + pca.dim_out(), 0.0);
                continue;
            }
            let mut b = block.to_vec();
            l2_normalize(&mut b);
            let mut y = pca.transform_vec(&b)?;
            l2_normalize(&mut y);
            out.extend_from_slice(&y);
        }
        l2_normalize(&mut out);
        Ok(out)
    }
}
