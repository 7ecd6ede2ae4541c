//! XFeat's sparse keypoint extraction (`detectAndCompute`) on the dense maps, reproduced exactly:
//! softmax over the 65 cell logits, the 64 cell probabilities laid out as a full-resolution heatmap,
//! 5x5 non-maximum suppression above a threshold, score = heatmap (nearest) x reliability (bilinear),
//! top-K, and descriptors sampled bicubically at the keypoints, L2-normalised.

use ndarray::{Array2, ArrayView3};

/// Sparse keypoints of one image.
#[derive(Clone, Debug)]
pub struct Keypoints {
    /// (N, 2): x, y in pixels of the network input.
    pub xy: Array2<f32>,
    pub scores: Vec<f32>,
    /// (N, 64), L2-normalised.
    pub descriptors: Array2<f32>,
}

/// Parameters of the extraction, with XFeat's defaults.
#[derive(Clone, Copy, Debug)]
pub struct KeypointConfig {
    pub top_k: usize,
    pub threshold: f32,
    pub nms_kernel: usize,
}

impl Default for KeypointConfig {
    fn default() -> Self {
        KeypointConfig { top_k: 4096, threshold: 0.05, nms_kernel: 5 }
    }
}

/// Full-resolution keypoint heatmap (H*8, W*8) from the (65, H, W) logits.
pub fn heatmap(logits: ArrayView3<f32>) -> Array2<f32> {
    let (c, h, w) = logits.dim();
    assert_eq!(c, 65, "XFeat keypoint logits have 65 channels");
    // Channel-last copy: each cell's 65 logits become contiguous (the map is channel-first).
    let cells = logits.permuted_axes([1, 2, 0]).as_standard_layout().into_owned();
    let cells = cells.as_slice().expect("standard layout");
    let mut out = Array2::<f32>::zeros((h * 8, w * 8));
    let mut e = [0f32; 65];
    for y in 0..h {
        for x in 0..w {
            let l = &cells[(y * w + x) * 65..(y * w + x + 1) * 65];
            let max = l.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mut sum = 0.0;
            for (ei, &li) in e.iter_mut().zip(l) {
                *ei = (li - max).exp();
                sum += *ei;
            }
            for (k, ek) in e.iter().take(64).enumerate() {
                out[[y * 8 + k / 8, x * 8 + k % 8]] = ek / sum;
            }
        }
    }
    out
}

/// Positions (x, y) that are the maximum of their k x k neighbourhood and above `threshold`, in
/// row-major order (as `torch.nonzero` returns them).
fn nms(heat: &Array2<f32>, threshold: f32, k: usize) -> Vec<(usize, usize)> {
    let (h, w) = heat.dim();
    let r = (k / 2) as isize;
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let v = heat[[y, x]];
            if v <= threshold {
                continue;
            }
            let mut is_max = true;
            'n: for dy in -r..=r {
                for dx in -r..=r {
                    let (yy, xx) = (y as isize + dy, x as isize + dx);
                    if yy < 0 || xx < 0 || yy >= h as isize || xx >= w as isize {
                        continue;
                    }
                    if heat[[yy as usize, xx as usize]] > v {
                        is_max = false;
                        break 'n;
                    }
                }
            }
            if is_max {
                out.push((x, y));
            }
        }
    }
    out
}

/// `grid_sample(align_corners=False)` source coordinate for a point normalised by XFeat's
/// `normgrid` (which divides by W-1, H-1 while grid_sample assumes align_corners=False).
fn source_coord(p: f32, full: usize, map: usize) -> f32 {
    let g = 2.0 * p / (full as f32 - 1.0) - 1.0;
    ((g + 1.0) * map as f32 - 1.0) / 2.0
}

fn bilinear(map: ArrayView3<f32>, c: usize, sx: f32, sy: f32) -> f32 {
    let (_, h, w) = map.dim();
    let (x0, y0) = (sx.floor(), sy.floor());
    let (fx, fy) = (sx - x0, sy - y0);
    let at = |x: f32, y: f32| -> f32 {
        if x < 0.0 || y < 0.0 || x >= w as f32 || y >= h as f32 {
            0.0
        } else {
            map[[c, y as usize, x as usize]]
        }
    };
    at(x0, y0) * (1.0 - fx) * (1.0 - fy) + at(x0 + 1.0, y0) * fx * (1.0 - fy) + at(x0, y0 + 1.0) * (1.0 - fx) * fy + at(x0 + 1.0, y0 + 1.0) * fx * fy
}

fn cubic_weights(t: f32) -> [f32; 4] {
    // PyTorch's bicubic convolution with A = -0.75.
    const A: f32 = -0.75;
    let c1 = |x: f32| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = |x: f32| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t)]
}

/// Bicubic sample of every channel at (sx, sy) from a channel-last (H, W, C) map, zero outside.
fn bicubic_all(map: &[f32], (h, w, c): (usize, usize, usize), sx: f32, sy: f32, out: &mut [f32]) {
    let (x0, y0) = (sx.floor(), sy.floor());
    let (wx, wy) = (cubic_weights(sx - x0), cubic_weights(sy - y0));
    out.iter_mut().for_each(|v| *v = 0.0);
    for (j, wyj) in wy.iter().enumerate() {
        let yy = y0 as isize - 1 + j as isize;
        if yy < 0 || yy >= h as isize {
            continue;
        }
        for (i, wxi) in wx.iter().enumerate() {
            let xx = x0 as isize - 1 + i as isize;
            if xx < 0 || xx >= w as isize {
                continue;
            }
            let wgt = wyj * wxi;
            let at = (yy as usize * w + xx as usize) * c;
            for (o, v) in out.iter_mut().zip(&map[at..at + c]) {
                *o += wgt * v;
            }
        }
    }
}

/// `detectAndCompute` for one image, from its (64,H,W) feats, (65,H,W) logits and (1,H,W) reliability.
pub fn detect_and_compute(
    feats: ArrayView3<f32>,
    logits: ArrayView3<f32>,
    reliability: ArrayView3<f32>,
    cfg: KeypointConfig,
) -> Keypoints {
    let (dim, h8, w8) = feats.dim();
    let heat = heatmap(logits);
    let (full_h, full_w) = heat.dim();
    let pts = nms(&heat, cfg.threshold, cfg.nms_kernel);
    let mut scored: Vec<(f32, usize, usize)> = pts
        .into_iter()
        .map(|(x, y)| {
            // Nearest sample of the full-resolution heatmap at the pixel is the pixel itself.
            let sx = source_coord(x as f32, full_w, w8);
            let sy = source_coord(y as f32, full_h, h8);
            let s = heat[[y, x]] * bilinear(reliability, 0, sx, sy);
            (s, x, y)
        })
        // XFeat marks (0, 0) as padding and drops it; a score must be positive to count.
        .filter(|&(s, x, y)| s > 0.0 && (x, y) != (0, 0))
        .collect();
    // Stable sort by descending score, ties in detection order, like argsort(-scores) on CPU.
    scored.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap_or(std::cmp::Ordering::Equal));
    scored.truncate(cfg.top_k);

    // L2-normalise the dense map first (as XFeat does), channel-last so each location's
    // descriptor is contiguous for the sampling below; then sample and normalise again.
    let mut hwc = feats.permuted_axes([1, 2, 0]).as_standard_layout().into_owned();
    let hwc = hwc.as_slice_mut().expect("standard layout");
    for v in hwc.chunks_mut(dim) {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= n);
    }
    let n = scored.len();
    let mut xy = Array2::<f32>::zeros((n, 2));
    let mut desc = Array2::<f32>::zeros((n, dim));
    let mut scores = Vec::with_capacity(n);
    let mut buf = vec![0f32; dim];
    for (i, &(s, x, y)) in scored.iter().enumerate() {
        xy[[i, 0]] = x as f32;
        xy[[i, 1]] = y as f32;
        scores.push(s);
        bicubic_all(hwc, (h8, w8, dim), source_coord(x as f32, full_w, w8), source_coord(y as f32, full_h, h8), &mut buf);
        let nrm = buf.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
        for k in 0..dim {
            desc[[i, k]] = buf[k] / nrm;
        }
    }
    Keypoints { xy, scores, descriptors: desc }
}
