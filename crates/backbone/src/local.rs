//! Local features from a backbone: what `vpr features` writes and what pooling consumes.
//!
//! * EfficientNet (DELF-style, dense): every cell of the stride-16 map is a candidate; its score is
//!   the activation's L2 norm (no trained DELF attention exists for these weights, and the norm is
//!   the usual untrained saliency proxy); the top-K cells are kept and L2-normalised.
//! * XFeat, `sparse`: `detectAndCompute` — NMS keypoints on the keypoint heatmap, scored with the
//!   reliability map, descriptors sampled bicubically at the keypoints.
//! * XFeat, `dense`: `extractDense` — stride-8 cells ranked by reliability, top-K.
//!
//! Coordinates are in the pixels of the original image (before the resize to multiples of 32), at
//! the centre of the feature's cell; `scale` is the cell's side in original pixels.

use crate::keypoints::{detect_and_compute, KeypointConfig};
use crate::{Backbone, Kind};
use anyhow::{bail, Result};
use image::RgbImage;
use ndarray::{s, Array2, Array4, ArrayView3, Axis, Ix3};

/// Local features of one image.
#[derive(Clone, Debug, Default)]
pub struct LocalFeatures {
    /// (N, D) descriptors, rows L2-normalised.
    pub desc: Array2<f32>,
    /// (N, 2) x, y in original-image pixels.
    pub xy: Array2<f32>,
    /// Side of each feature's cell, in original-image pixels.
    pub scale: Vec<f32>,
    /// Saliency score (higher = kept first).
    pub score: Vec<f32>,
    /// Original image (width, height).
    pub image_size: (u32, u32),
}

impl LocalFeatures {
    pub fn len(&self) -> usize {
        self.desc.nrows()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// How features are taken from a backbone's maps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    Dense,
    Sparse,
}

#[derive(Clone, Copy, Debug)]
pub struct ExtractConfig {
    /// Features kept per image.
    pub top_k: usize,
    /// Longer image side is scaled down to at most this many pixels before the network.
    pub max_side: u32,
    pub mode: Mode,
}

impl Default for ExtractConfig {
    fn default() -> Self {
        ExtractConfig { top_k: 1000, max_side: 640, mode: Mode::Dense }
    }
}

/// An image resized for the network, with the factors back to original pixels.
pub struct Prepared {
    pub tensor: Array4<f32>,
    pub original: (u32, u32),
    /// original pixels per network pixel, x and y.
    pub factor: (f32, f32),
}

/// Network input size for an image: scaled down so the longer side is at most `max_side`, then
/// each side floored to a multiple of 32 (at least 32) — the policy of XFeat's own preprocessing.
pub fn network_size(w: u32, h: u32, max_side: u32) -> (u32, u32) {
    let s = (max_side as f64 / w.max(h) as f64).min(1.0);
    let f = |v: u32| (((v as f64 * s) as u32) / 32 * 32).max(32);
    (f(w), f(h))
}

/// Resize (bilinear) to the network size and lay out as (1, 3, H, W) 0..255 floats.
pub fn prepare(img: &RgbImage, max_side: u32) -> Prepared {
    let (w, h) = img.dimensions();
    let (nw, nh) = network_size(w, h, max_side);
    let tensor = if (nw, nh) == (w, h) {
        crate::image_tensor(img)
    } else {
        crate::image_tensor(&image::imageops::resize(img, nw, nh, image::imageops::FilterType::Triangle))
    };
    Prepared { tensor, original: (w, h), factor: (w as f32 / nw as f32, h as f32 / nh as f32) }
}

/// Dense top-K selection on a (C, H, W) map: `scores` per cell (row-major), cells of `stride` px.
pub fn dense_top_k(map: ArrayView3<f32>, scores: &[f32], stride: f32, k: usize, p: &Prepared) -> LocalFeatures {
    let (c, h, w) = map.dim();
    let mut order: Vec<usize> = (0..h * w).collect();
    order.sort_by(|&a, &b| scores[b].partial_cmp(&scores[a]).unwrap_or(std::cmp::Ordering::Equal));
    order.truncate(k);
    let n = order.len();
    let mut desc = Array2::<f32>::zeros((n, c));
    let mut xy = Array2::<f32>::zeros((n, 2));
    let mut score = Vec::with_capacity(n);
    for (i, &cell) in order.iter().enumerate() {
        let (row, col) = (cell / w, cell % w);
        let v = map.slice(s![.., row, col]);
        let norm = v.dot(&v).sqrt().max(1e-12);
        desc.row_mut(i).assign(&(&v / norm));
        xy[[i, 0]] = (col as f32 + 0.5) * stride * p.factor.0;
        xy[[i, 1]] = (row as f32 + 0.5) * stride * p.factor.1;
        score.push(scores[cell]);
    }
    let scale = vec![stride * p.factor.0.max(p.factor.1); n];
    LocalFeatures { desc, xy, scale, score, image_size: p.original }
}

fn l2_scores(map: ArrayView3<f32>) -> Vec<f32> {
    let (c, h, w) = map.dim();
    let mut out = vec![0f32; h * w];
    for k in 0..c {
        for (o, v) in out.iter_mut().zip(map.index_axis(Axis(0), k).iter()) {
            *o += v * v;
        }
    }
    out.iter_mut().for_each(|v| *v = v.sqrt());
    out
}

/// Extract local features of a batch of prepared images that share one network size.
pub fn extract_batch(net: &mut Backbone, batch: &[&Prepared], cfg: ExtractConfig) -> Result<Vec<LocalFeatures>> {
    if batch.is_empty() {
        return Ok(vec![]);
    }
    let dims = batch[0].tensor.dim();
    if batch.iter().any(|p| p.tensor.dim() != dims) {
        bail!("a batch must hold images of one network size");
    }
    let views: Vec<_> = batch.iter().map(|p| p.tensor.view()).collect();
    let input = ndarray::concatenate(Axis(0), &views)?;
    let names = net.output_names().to_vec();
    let outs = net.run(input.view())?;
    let find = |n: &str| names.iter().position(|x| x == n);
    let mut result = Vec::with_capacity(batch.len());
    match net.kind {
        Kind::EffnetLite0 | Kind::EffnetLite2 => {
            let Some(i) = find("s16") else { bail!("backbone session lacks the s16 output") };
            for (b, p) in batch.iter().enumerate() {
                let map = outs[i].index_axis(Axis(0), b).into_dimensionality::<Ix3>()?;
                let scores = l2_scores(map);
                result.push(dense_top_k(map, &scores, 16.0, cfg.top_k, p));
            }
        }
        Kind::Xfeat => {
            let (Some(fi), Some(ki), Some(ri)) = (find("feats"), find("keypoint_logits"), find("reliability")) else {
                bail!("XFeat session lacks an output")
            };
            for (b, p) in batch.iter().enumerate() {
                let feats = outs[fi].index_axis(Axis(0), b).into_dimensionality::<Ix3>()?;
                let rel = outs[ri].index_axis(Axis(0), b).into_dimensionality::<Ix3>()?;
                match cfg.mode {
                    Mode::Dense => {
                        let scores: Vec<f32> = rel.iter().copied().collect();
                        result.push(dense_top_k(feats, &scores, 8.0, cfg.top_k, p));
                    }
                    Mode::Sparse => {
                        let logits = outs[ki].index_axis(Axis(0), b).into_dimensionality::<Ix3>()?;
                        let kp = detect_and_compute(feats, logits, rel, KeypointConfig { top_k: cfg.top_k, ..Default::default() });
                        let mut xy = kp.xy;
                        xy.column_mut(0).mapv_inplace(|v| v * p.factor.0);
                        xy.column_mut(1).mapv_inplace(|v| v * p.factor.1);
                        let n = xy.nrows();
                        result.push(LocalFeatures {
                            desc: kp.descriptors,
                            xy,
                            scale: vec![p.factor.0.max(p.factor.1); n],
                            score: kp.scores,
                            image_size: p.original,
                        });
                    }
                }
            }
        }
    }
    Ok(result)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn network_sizes() {
        assert_eq!(network_size(640, 480, 640), (640, 480));
        assert_eq!(network_size(3264, 2448, 640), (640, 480));
        assert_eq!(network_size(64, 32, 640), (64, 32));
        assert_eq!(network_size(20, 10, 640), (32, 32));
        assert_eq!(network_size(1000, 700, 640), (640, 448));
    }

    #[test]
    fn dense_selection_keeps_the_strongest_cells() {
        // 2 channels, 2x3 map; the cell (1, 2) has the largest norm, then (0, 0).
        let map = ndarray::Array3::from_shape_vec((2, 2, 3), vec![3., 0., 0., 0., 0., 6., 4., 1., 0., 0., 0., 8.]).unwrap();
        let p = Prepared { tensor: Array4::zeros((1, 3, 32, 48)), original: (96, 64), factor: (2.0, 2.0) };
        let f = dense_top_k(map.view(), &l2_scores(map.view()), 16.0, 2, &p);
        assert_eq!(f.score, vec![10.0, 5.0]);
        assert_eq!(f.xy.row(0).to_vec(), vec![(2.0 + 0.5) * 32.0, (1.0 + 0.5) * 32.0]);
        assert_eq!(f.desc.row(1).to_vec(), vec![0.6, 0.8]);
    }
}
