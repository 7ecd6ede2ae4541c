//! Naming a re-ranking the same way everywhere — `vpr eval --rerank`, `vpr query --rerank`,
//! `vpr serve --rerank` and an index's record of the local features it stores:
//!
//! ```text
//! rerank(xfeat;k=100)                       XFeat keypoints, verify the top 100
//! rerank(xfeat;k=100;n=2048;min=20;f)       2048 keypoints, 20 inliers to count, fundamental
//! rerank(effnet-lite0;k=50;px=12)           stride-16 cells as features, 12 px threshold
//! ```
//!
//! Options: `k` candidates verified (default 100), `n` local features per image (1024), `min`
//! inliers for a candidate to count as verified (15), `px` the RANSAC threshold in pixels (3 for
//! keypoints, 12 for stride-16 cells), `f` a fundamental matrix instead of a homography,
//! `fused=W` the soft score (global + W x inliers/100) instead of "verified first".

use std::fmt;
use std::str::FromStr;

use vpr_core::{BackboneKind, ExtractConfig, Layer, Mode};

use crate::rerank::{ModelKind, RerankConfig, RerankScore};

/// A re-ranking by geometric verification, by name.
#[derive(Debug, Clone, PartialEq)]
pub struct RerankSpec {
    /// Whose local features are matched: XFeat keypoints, or an EfficientNet's stride-16 cells.
    pub backbone: BackboneKind,
    /// Candidates verified per query.
    pub k: usize,
    /// Local features kept per image.
    pub features: usize,
    pub min_inliers: usize,
    pub threshold_px: f64,
    pub model: ModelKind,
    /// Some(w): fused score; None: verified candidates first, by inliers.
    pub fused: Option<f32>,
}

impl RerankSpec {
    /// The layer the features come from (keypoints for XFeat, s16 for EfficientNets).
    pub fn layer(&self) -> Layer {
        if self.backbone == BackboneKind::Xfeat {
            Layer::Keypoints
        } else {
            Layer::S16
        }
    }

    fn default_threshold(backbone: BackboneKind) -> f64 {
        if backbone == BackboneKind::Xfeat {
            3.0
        } else {
            12.0
        }
    }

    /// How the backbone extracts the features this re-ranking matches (unit descriptors).
    pub fn extract_config(&self, max_side: u32) -> ExtractConfig {
        ExtractConfig { top_k: self.features, max_side, mode: self.layer().mode(), normalize: true, upscale_to: None }
    }

    /// The verification settings.
    pub fn config(&self, seed: u64) -> RerankConfig {
        let mut c = RerankConfig { verify_top: self.k, ..RerankConfig::default() };
        c.verify.model = self.model;
        c.verify.ransac.threshold = self.threshold_px;
        c.verify.ransac.seed = seed;
        c.score = match self.fused {
            Some(weight) => RerankScore::Fused { min_inliers: self.min_inliers, weight, saturation: 100 },
            None => RerankScore::Lexicographic { min_inliers: self.min_inliers },
        };
        c
    }

    /// Whether features of `mode` fit this re-ranking.
    pub fn mode(&self) -> Mode {
        self.layer().mode()
    }
}

impl fmt::Display for RerankSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "rerank({};k={}", self.backbone, self.k)?;
        if self.features != 1024 {
            write!(f, ";n={}", self.features)?;
        }
        if self.min_inliers != 15 {
            write!(f, ";min={}", self.min_inliers)?;
        }
        if self.threshold_px != Self::default_threshold(self.backbone) {
            write!(f, ";px={}", self.threshold_px)?;
        }
        if self.model == ModelKind::Fundamental {
            f.write_str(";f")?;
        }
        if let Some(w) = self.fused {
            write!(f, ";fused={w}")?;
        }
        f.write_str(")")
    }
}

impl FromStr for RerankSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let t: String = s.chars().filter(|c| !c.is_whitespace()).collect();
        let inner = t
            .strip_prefix("rerank(")
            .and_then(|r| r.strip_suffix(')'))
            .ok_or_else(|| format!("{s:?}: expected rerank(<backbone>;k=N;...), e.g. rerank(xfeat;k=100)"))?;
        let mut parts = inner.split(';');
        let backbone: BackboneKind = parts.next().unwrap_or("").parse()?;
        let mut spec = RerankSpec {
            backbone,
            k: 100,
            features: 1024,
            min_inliers: 15,
            threshold_px: Self::default_threshold(backbone),
            model: ModelKind::Homography,
            fused: None,
        };
        let num = |k: &str, v: &str| -> Result<usize, String> {
            v.parse::<usize>().ok().filter(|&n| n > 0).ok_or(format!("{s:?}: {k}={v} is not a positive whole number"))
        };
        for p in parts {
            match p.split_once('=') {
                Some(("k", v)) => spec.k = num("k", v)?,
                Some(("n", v)) => spec.features = num("n", v)?,
                Some(("min", v)) => spec.min_inliers = num("min", v)?,
                Some(("px", v)) => {
                    spec.threshold_px = v.parse::<f64>().ok().filter(|x| x.is_finite() && *x > 0.0).ok_or(format!("{s:?}: px={v} is not a positive number"))?
                }
                Some(("fused", v)) => {
                    spec.fused = Some(v.parse::<f32>().ok().filter(|x| x.is_finite() && *x > 0.0).ok_or(format!("{s:?}: fused={v} is not a positive number"))?)
                }
                None if p == "f" => spec.model = ModelKind::Fundamental,
                None if p == "h" => spec.model = ModelKind::Homography,
                _ => return Err(format!("{s:?}: unknown option {p:?} (k=, n=, min=, px=, f, fused=)")),
            }
        }
        Ok(spec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for s in ["rerank(xfeat;k=100)", "rerank(xfeat;k=50;n=2048;min=20;f)", "rerank(effnet-lite0;k=100;px=8;fused=0.5)"] {
            let r: RerankSpec = s.parse().unwrap();
            assert_eq!(r.to_string(), s);
        }
        let r: RerankSpec = "rerank(effnet-lite0;k=10)".parse().unwrap();
        assert_eq!((r.layer(), r.threshold_px), (Layer::S16, 12.0));
        assert_eq!(r.config(1).verify_top, 10);
        assert!("rerank(resnet;k=1)".parse::<RerankSpec>().is_err());
        assert!("rerank(xfeat;k=0)".parse::<RerankSpec>().is_err());
        assert!("rerank(xfeat;fast)".parse::<RerankSpec>().is_err());
        assert!("xfeat".parse::<RerankSpec>().is_err());
    }
}
