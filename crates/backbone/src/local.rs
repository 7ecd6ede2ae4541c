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
use crate::{Backbone, BackboneKind as Kind};
use anyhow::{bail, Result};
use image::RgbImage;
use ndarray::{s, Array2, Array4, ArrayView2, ArrayView3, Axis, Ix3};

pub use vpr_core::{l2_normalize, l2_normalize_rows, ExtractConfig, LocalFeatures, Mode, DEFAULT_TOP_K};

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

/// [`prepare`] with every image setting of `cfg`: a small image is first scaled up to
/// `cfg.upscale_to` (Catmull-Rom; feature positions then refer to the scaled image), then resized
/// for the network.
pub fn prepare_for(img: &RgbImage, cfg: &ExtractConfig) -> Prepared {
    match cfg.upscale_to {
        Some(u) if img.width().max(img.height()) < u => {
            let s = u as f64 / img.width().max(img.height()) as f64;
            let w = ((img.width() as f64 * s).round() as u32).max(1);
            let h = ((img.height() as f64 * s).round() as u32).max(1);
            prepare(&image::imageops::resize(img, w, h, image::imageops::FilterType::CatmullRom), cfg.max_side)
        }
        _ => prepare(img, cfg.max_side),
    }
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

/// Where per-location selection scores come from.
#[derive(Debug, Clone, Copy)]
pub enum ScoreSource<'a> {
    /// L2 norm of the activation vector at each location (DELF without the attention head: strong
    /// activations ~ salient structure).
    ActivationNorm,
    /// An externally computed H x W map aligned with the feature map (XFeat reliability, or a
    /// learned attention later).
    Map(ArrayView2<'a, f32>),
}

/// Parameters of [`select_top_k`].
#[derive(Debug, Clone, PartialEq)]
pub struct SelectConfig {
    /// Keep at most this many locations (highest scores first).
    pub top_k: usize,
    /// Drop locations whose score is below this value.
    pub min_score: Option<f32>,
    /// Pixel stride of the feature map (one cell covers stride x stride network pixels).
    pub stride: f32,
    /// Image size (width, height) in pixels; None means (W * stride, H * stride).
    pub image_size: Option<(u32, u32)>,
    /// L2-normalise each kept descriptor (DELF-style); false keeps raw (ReLU, non-negative)
    /// activations, as MAC/SPoC/GeM expect.
    pub normalize: bool,
}

impl SelectConfig {
    /// Top 1000, no threshold, image size from the map, normalised rows.
    pub fn with_stride(stride: f32) -> Self {
        SelectConfig { top_k: DEFAULT_TOP_K, min_score: None, stride, image_size: None, normalize: true }
    }
}

fn activation_norms(map: ArrayView3<f32>) -> Vec<f32> {
    let (_, h, w) = map.dim();
    let mut s = vec![0f32; h * w];
    for ch in map.axis_iter(Axis(0)) {
        for (v, acc) in ch.iter().zip(s.iter_mut()) {
            *acc += v * v;
        }
    }
    s.iter_mut().for_each(|v| *v = v.sqrt());
    s
}

/// Select the `top_k` best-scoring locations of a dense (C, H, W) map. Rows come out sorted by
/// decreasing score (ties: row-major order), positions at the cell centres in map-pixel units.
pub fn select_top_k(map: ArrayView3<f32>, score: ScoreSource<'_>, cfg: &SelectConfig) -> Result<LocalFeatures> {
    let (c, h, w) = map.dim();
    if !(cfg.stride.is_finite() && cfg.stride > 0.0) {
        bail!("stride must be positive, got {}", cfg.stride);
    }
    if map.iter().any(|v| !v.is_finite()) {
        bail!("non-finite value in the feature map");
    }
    let scores: Vec<f32> = match score {
        ScoreSource::ActivationNorm => activation_norms(map),
        ScoreSource::Map(m) => {
            if m.dim() != (h, w) {
                bail!("score map is {:?}, the feature map is {h}x{w}", m.dim());
            }
            if m.iter().any(|v| v.is_nan()) {
                bail!("NaN in the score map");
            }
            m.iter().copied().collect()
        }
    };
    let mut order: Vec<usize> = (0..h * w).filter(|&i| cfg.min_score.is_none_or(|t| scores[i] >= t)).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order.truncate(cfg.top_k);
    let n = order.len();
    let mut desc = Array2::<f32>::zeros((n, c));
    let mut xy = Array2::<f32>::zeros((n, 2));
    for (r, &loc) in order.iter().enumerate() {
        let (row, col) = (loc / w, loc % w);
        desc.row_mut(r).assign(&map.slice(s![.., row, col]));
        xy[[r, 0]] = (col as f32 + 0.5) * cfg.stride;
        xy[[r, 1]] = (row as f32 + 0.5) * cfg.stride;
    }
    if cfg.normalize {
        l2_normalize_rows(&mut desc);
    }
    let image_size = cfg.image_size.unwrap_or(((w as f32 * cfg.stride).round() as u32, (h as f32 * cfg.stride).round() as u32));
    let score = order.iter().map(|&i| scores[i]).collect();
    Ok(LocalFeatures { desc, xy, scale: vec![cfg.stride; n], score, image_size })
}

/// Map network-pixel positions and scales of `f` to original-image pixels.
fn to_original(mut f: LocalFeatures, p: &Prepared) -> LocalFeatures {
    f.xy.column_mut(0).mapv_inplace(|v| v * p.factor.0);
    f.xy.column_mut(1).mapv_inplace(|v| v * p.factor.1);
    let s = p.factor.0.max(p.factor.1);
    f.scale.iter_mut().for_each(|v| *v *= s);
    f.image_size = p.original;
    f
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
            let sel = SelectConfig { top_k: cfg.top_k, normalize: cfg.normalize, ..SelectConfig::with_stride(16.0) };
            for (b, p) in batch.iter().enumerate() {
                let map = outs[i].index_axis(Axis(0), b).into_dimensionality::<Ix3>()?;
                result.push(to_original(select_top_k(map, ScoreSource::ActivationNorm, &sel)?, p));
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
                        let sel = SelectConfig { top_k: cfg.top_k, normalize: cfg.normalize, ..SelectConfig::with_stride(8.0) };
                        let score = ScoreSource::Map(rel.index_axis(Axis(0), 0));
                        result.push(to_original(select_top_k(feats, score, &sel)?, p));
                    }
                    Mode::Sparse => {
                        let logits = outs[ki].index_axis(Axis(0), b).into_dimensionality::<Ix3>()?;
                        let kp = detect_and_compute(feats, logits, rel, KeypointConfig { top_k: cfg.top_k, ..Default::default() });
                        let n = kp.xy.nrows();
                        let f = LocalFeatures { desc: kp.descriptors, xy: kp.xy, scale: vec![1.0; n], score: kp.scores, image_size: p.original };
                        result.push(to_original(f, p));
                    }
                }
            }
        }
    }
    Ok(result)
}

#[cfg(test)]
mod selection_tests;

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
        let sel = SelectConfig { top_k: 2, ..SelectConfig::with_stride(16.0) };
        let f = to_original(select_top_k(map.view(), ScoreSource::ActivationNorm, &sel).unwrap(), &p);
        assert_eq!(f.score, vec![10.0, 5.0]);
        assert_eq!(f.xy.row(0).to_vec(), vec![(2.0 + 0.5) * 32.0, (1.0 + 0.5) * 32.0]);
        assert_eq!(f.desc.row(1).to_vec(), vec![0.6, 0.8]);
        assert_eq!(f.scale, vec![32.0, 32.0]);
        assert_eq!(f.image_size, (96, 64));
        f.validate().unwrap();
    }
}
