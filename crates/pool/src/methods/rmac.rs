//! R-MAC: regional maximum activations of convolutions (Tolias, Sicre &
//! Jégou, ICLR 2016).
//!
//! Square regions are laid out at `L` scales on the feature-map grid. At
//! scale `l` (1-based) the side is `floor(2·min(W,H)/(l+1))` cells, with `l`
//! regions along the short side and `l + e` along the long side, where the
//! extra count `e ∈ 1..=6` (0 for a square map) is the one whose overlap
//! between consecutive regions is closest to 40 %; positions are spread
//! uniformly. (This follows the authors' reference code, also used by
//! Radenović's `cirtorch`; for a square map L = 3 gives 1 + 4 + 9 = 14
//! regions.) Each region is max-pooled (MAC), L2-normalised, the regional
//! vectors summed, and the sum L2-normalised. The original paper also
//! PCA-whitens each regional vector before summing; that needs a learned
//! whitening and is left to the caller, and `cirtorch`'s extra whole-map
//! region is not included.

use ndarray::ArrayView3;
use serde::{Deserialize, Serialize};

use crate::error::{PoolError, Result};
use crate::local::{l2_normalize, LocalFeatures};

/// Default number of scales.
pub const DEFAULT_RMAC_LEVELS: usize = 3;

/// Target overlap between neighbouring regions.
const OVERLAP: f64 = 0.4;

/// A square region of the feature grid, in cells: columns `x .. x + size`,
/// rows `y .. y + size`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Region {
    pub x: usize,
    pub y: usize,
    pub size: usize,
}

/// The R-MAC regions of a `width x height` grid at `levels` scales.
pub fn rmac_regions(width: usize, height: usize, levels: usize) -> Vec<Region> {
    if width == 0 || height == 0 {
        return Vec::new();
    }
    let short = width.min(height) as f64;
    let long = width.max(height) as f64;
    let mut extra = 0usize;
    if width != height {
        let mut best = f64::INFINITY;
        for steps in 2..=7usize {
            let b = (long - short) / (steps - 1) as f64;
            let err = (((short * short - short * b) / (short * short)) - OVERLAP).abs();
            if err < best {
                best = err;
                extra = steps - 1;
            }
        }
    }
    let (extra_w, extra_h) = if height < width { (extra, 0) } else { (0, extra) };
    let mut regions = Vec::new();
    for l in 1..=levels {
        let wl = (2.0 * short / (l as f64 + 1.0)).floor();
        if wl < 1.0 {
            continue;
        }
        let wl2 = (wl / 2.0 - 1.0).floor();
        let starts = |count: usize, extent: usize| -> Vec<usize> {
            let b = if count == 1 { 0.0 } else { (extent as f64 - wl) / (count - 1) as f64 };
            (0..count)
                .map(|i| ((wl2 + i as f64 * b).floor() - wl2).max(0.0) as usize)
                .collect()
        };
        let xs = starts(l + extra_w, width);
        let ys = starts(l + extra_h, height);
        for &y in &ys {
            for &x in &xs {
                regions.push(Region { x, y, size: wl as usize });
            }
        }
    }
    regions
}

fn check_levels(levels: usize) -> Result<()> {
    if levels == 0 {
        return Err(PoolError::InvalidArgument("R-MAC needs at least one level".into()));
    }
    Ok(())
}

/// Sums L2-normalised regional max vectors and L2-normalises the sum.
fn aggregate(c: usize, regions: &[Region], mut region_max: impl FnMut(&Region, &mut [f32]) -> bool) -> Vec<f32> {
    let mut acc = vec![0f32; c];
    let mut r = vec![0f32; c];
    for reg in regions {
        r.iter_mut().for_each(|v| *v = f32::NEG_INFINITY);
        if region_max(reg, &mut r) {
            l2_normalize(&mut r);
            acc.iter_mut().zip(&r).for_each(|(a, v)| *a += v);
        }
    }
    l2_normalize(&mut acc);
    acc
}

/// R-MAC of a dense `(C, H, W)` feature map (raw activations).
pub fn rmac(map: ArrayView3<f32>, levels: usize) -> Result<Vec<f32>> {
    check_levels(levels)?;
    if map.iter().any(|v| !v.is_finite()) {
        return Err(PoolError::NonFinite("R-MAC feature map"));
    }
    let (c, h, w) = map.dim();
    let regions = rmac_regions(w, h, levels);
    Ok(aggregate(c, &regions, |reg, out| {
        for (ch, o) in out.iter_mut().enumerate() {
            for y in reg.y..(reg.y + reg.size).min(h) {
                for x in reg.x..(reg.x + reg.size).min(w) {
                    *o = o.max(map[[ch, y, x]]);
                }
            }
        }
        reg.size > 0
    }))
}

/// R-MAC of a (possibly sparse) feature set whose positions lie on a grid of
/// the given pixel `stride`: feature `(x, y)` belongs to cell
/// `(floor(x / stride), floor(y / stride))` of a
/// `ceil(w / stride) x ceil(h / stride)` grid. Regions without any feature
/// are skipped. On the full set of a map (`local::all_locations`) this
/// equals [`rmac`] of that map.
pub fn rmac_features(f: &LocalFeatures, stride: f32, levels: usize) -> Result<Vec<f32>> {
    crate::local::validate(f)?;
    check_levels(levels)?;
    if !(stride.is_finite() && stride > 0.0) {
        return Err(PoolError::InvalidArgument(format!("stride must be positive, got {stride}")));
    }
    let gw = (f.image_size.0 as f32 / stride).ceil().max(1.0) as usize;
    let gh = (f.image_size.1 as f32 / stride).ceil().max(1.0) as usize;
    let cells: Vec<(usize, usize)> = f
        .xy
        .rows()
        .into_iter()
        .map(|p| {
            let cx = ((p[0] / stride).floor().max(0.0) as usize).min(gw - 1);
            let cy = ((p[1] / stride).floor().max(0.0) as usize).min(gh - 1);
            (cx, cy)
        })
        .collect();
    let regions = rmac_regions(gw, gh, levels);
    Ok(aggregate(f.dim(), &regions, |reg, out| {
        let mut any = false;
        for (row, &(cx, cy)) in f.desc.rows().into_iter().zip(&cells) {
            if cx >= reg.x && cx < reg.x + reg.size && cy >= reg.y && cy < reg.y + reg.size {
                any = true;
                out.iter_mut().zip(row.iter()).for_each(|(o, &v)| *o = o.max(v));
            }
        }
        any
    }))
}
