//! Local features of one image — what a backbone produces and every pooling method consumes —
//! and the settings a backbone is asked to produce them with.

use ndarray::Array2;
use serde::{Deserialize, Serialize};

/// Default number of locations kept per image (DELF keeps up to 1000).
pub const DEFAULT_TOP_K: usize = 1000;

/// Local features of one image.
#[derive(Clone, Debug, Default)]
pub struct LocalFeatures {
    /// (N, D) descriptors (L2-normalised rows unless raw activations were asked for).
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
    /// Build a feature set with unit scales, checking that the parts agree and are finite.
    pub fn new(desc: Array2<f32>, xy: Array2<f32>, score: Vec<f32>, image_size: (u32, u32)) -> Result<Self, String> {
        let scale = vec![1.0; desc.nrows()];
        let f = LocalFeatures { desc, xy, scale, score, image_size };
        f.validate()?;
        Ok(f)
    }

    /// Check the invariants: one xy pair, score and scale per descriptor, a positive image size,
    /// finite values. Fields are public, so consumers re-check before trusting them.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.desc.nrows();
        if self.xy.dim() != (n, 2) {
            return Err(format!("local features: xy is {:?}, expected ({n}, 2)", self.xy.dim()));
        }
        if self.score.len() != n || self.scale.len() != n {
            return Err(format!("local features: {n} descriptors but {} scores, {} scales", self.score.len(), self.scale.len()));
        }
        if self.image_size.0 == 0 || self.image_size.1 == 0 {
            return Err(format!("local features: image size must be positive, got {:?}", self.image_size));
        }
        if self.desc.iter().chain(self.xy.iter()).any(|v| !v.is_finite()) {
            return Err("local features: non-finite descriptor or position".into());
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.desc.nrows()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.desc.ncols()
    }

    /// The first `n` features (they are sorted by score, so this is the top-`n` selection).
    pub fn prefix(&self, n: usize) -> LocalFeatures {
        let n = n.min(self.len());
        LocalFeatures {
            desc: self.desc.slice(ndarray::s![..n, ..]).to_owned(),
            xy: self.xy.slice(ndarray::s![..n, ..]).to_owned(),
            scale: self.scale[..n].to_vec(),
            score: self.score[..n].to_vec(),
            image_size: self.image_size,
        }
    }

    /// Every cell of a dense `(C, H, W)` map in row-major order (feature `i` is cell `i`, at the
    /// cell centre, with `stride`-pixel cells; score = the activation's L2 norm): the full set
    /// R-MAC and the spatial methods can run on.
    pub fn from_map(map: ndarray::ArrayView3<f32>, stride: f32, normalize: bool) -> Result<Self, String> {
        let (c, h, w) = map.dim();
        if !(stride.is_finite() && stride > 0.0) {
            return Err(format!("stride must be positive, got {stride}"));
        }
        let mut desc = Array2::<f32>::zeros((h * w, c));
        let mut xy = Array2::<f32>::zeros((h * w, 2));
        for row in 0..h {
            for col in 0..w {
                let i = row * w + col;
                desc.row_mut(i).assign(&map.slice(ndarray::s![.., row, col]));
                xy[[i, 0]] = (col as f32 + 0.5) * stride;
                xy[[i, 1]] = (row as f32 + 0.5) * stride;
            }
        }
        let score: Vec<f32> = desc.rows().into_iter().map(|r| r.dot(&r).sqrt()).collect();
        if normalize {
            l2_normalize_rows(&mut desc);
        }
        let image_size = (((w as f32) * stride).round() as u32, ((h as f32) * stride).round() as u32);
        let f = LocalFeatures { desc, xy, scale: vec![stride; h * w], score, image_size };
        f.validate()?;
        Ok(f)
    }

    /// Bytes held by the arrays (for memory estimates).
    pub fn heap_bytes(&self) -> usize {
        4 * (self.desc.len() + self.xy.len() + self.scale.len() + self.score.len())
    }
}

/// Dense map cells or detected keypoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    Dense,
    Sparse,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Dense => "dense",
            Mode::Sparse => "sparse",
        }
    }
}

/// How a backbone extracts local features.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ExtractConfig {
    /// Features kept per image (`usize::MAX`: all).
    pub top_k: usize,
    /// Longer image side is scaled down to at most this many pixels before the network.
    pub max_side: u32,
    pub mode: Mode,
    /// L2-normalise dense descriptors (DELF-style); false keeps raw activations for MAC/SPoC/GeM.
    /// XFeat keypoint descriptors are always unit vectors.
    pub normalize: bool,
    /// Images whose longer side is below this are first scaled up to it (tiny thumbnails, e.g.
    /// Nordland's 64x32, would otherwise give a handful of features). None: never.
    #[serde(default)]
    pub upscale_to: Option<u32>,
}

impl Default for ExtractConfig {
    fn default() -> Self {
        ExtractConfig { top_k: DEFAULT_TOP_K, max_side: 640, mode: Mode::Dense, normalize: true, upscale_to: None }
    }
}

/// Scale every row to unit L2 norm; rows with norm below 1e-12 (all-zero activations) are left as
/// they are rather than turned into NaN.
pub fn l2_normalize_rows(x: &mut Array2<f32>) {
    for mut r in x.rows_mut() {
        let n = r.dot(&r).sqrt();
        if n > 1e-12 {
            r.mapv_inplace(|v| v / n);
        }
    }
}

/// Scale `v` to unit L2 norm in place (unchanged if its norm is below 1e-12). The norm is summed in
/// f64: global descriptors reach 200,000 dimensions.
pub fn l2_normalize(v: &mut [f32]) {
    let n = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt();
    if n > 1e-12 {
        let inv = (1.0 / n) as f32;
        v.iter_mut().for_each(|x| *x *= inv);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_and_prefix() {
        let f = LocalFeatures::new(
            Array2::from_shape_vec((3, 2), vec![3.0, 4.0, 1.0, 0.0, 0.0, 2.0]).unwrap(),
            Array2::zeros((3, 2)),
            vec![5.0, 2.0, 1.0],
            (32, 32),
        )
        .unwrap();
        let p = f.prefix(2);
        assert_eq!(p.len(), 2);
        assert_eq!(p.score, vec![5.0, 2.0]);
        assert_eq!(f.prefix(10).len(), 3);
        let mut bad = f.clone();
        bad.score.pop();
        assert!(bad.validate().is_err());
        let mut d = f.desc.clone();
        l2_normalize_rows(&mut d);
        assert_eq!(d.row(0).to_vec(), vec![0.6, 0.8]);
    }
}
