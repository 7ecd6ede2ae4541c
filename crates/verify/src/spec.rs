//! Naming a re-ranking the same way everywhere — `vpr eval --rerank`, `vpr query --rerank`,
//! `vpr serve --rerank` and an index's record of the local features it stores:
//!
//! ```text
//! rerank(xfeat;k=100)                       XFeat keypoints, verify the top 100
//! rerank(xfeat;k=100;n=2048;min=20;f)       2048 keypoints, 20 inliers to count, fundamental
//! rerank(effnet-lite0;k=50;px=12)           stride-16 cells as features, 12 px threshold
//! rerank(xfeat;k=100;lex)                   verified candidates first, by inliers
//! ```
//!
//! Options: `k` candidates verified (default 100), `n` local features per image (1024), `min`
//! inliers for a candidate to count as verified (15), `px` the RANSAC threshold in pixels (3 for
//! keypoints, 12 for stride-16 cells), `f` a fundamental matrix instead of a homography. The
//! score (see `rerank`'s notes): by default the global score in units of the shortlist's spread
//! plus 6 x min(inliers, 100)/100 for verified candidates (`z=W` another weight); `fused=W` the
//! same bonus on the raw global score; `lex` verified candidates first, by inliers.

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
    pub score: ScoreRule,
}

/// How inliers and the global score combine, as the spec names it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ScoreRule {
    /// `z=W` (default W = 6): standardised global score + W x min(inliers, 100)/100.
    Standardized(f32),
    /// `fused=W`: raw global score + W x min(inliers, 100)/100.
    Fused(f32),
    /// `lex`: verified candidates first, by inliers; the rest in first-stage order.
    Lexicographic,
}

/// The default weight of `z=`: the default rule's.
const DEFAULT_Z: f32 = RerankScore::DEFAULT_WEIGHT;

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
        c.score = match self.score {
            ScoreRule::Standardized(weight) => RerankScore::Standardized { min_inliers: self.min_inliers, weight, saturation: 100 },
            ScoreRule::Fused(weight) => RerankScore::Fused { min_inliers: self.min_inliers, weight, saturation: 100 },
            ScoreRule::Lexicographic => RerankScore::Lexicographic { min_inliers: self.min_inliers },
        };
        c
    }

    /// The score a re-ranked candidate is reported (and the position estimated) with: the rule's
    /// own score, or under `lex`, for a verified candidate, its global score raised above every
    /// unverified one (global + 1 + inliers/1000) so the order and the scores agree.
    pub fn output_score<Id>(&self, c: &crate::rerank::Reranked<Id>) -> f32 {
        match self.score {
            ScoreRule::Lexicographic if c.verified => c.global_score + 1.0 + c.inliers as f32 / 1000.0,
            ScoreRule::Lexicographic => c.global_score,
            _ => c.score as f32,
        }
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
        match self.score {
            ScoreRule::Standardized(w) if w == DEFAULT_Z => {}
            ScoreRule::Standardized(w) => write!(f, ";z={w}")?,
            ScoreRule::Fused(w) => write!(f, ";fused={w}")?,
            ScoreRule::Lexicographic => f.write_str(";lex")?,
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
            score: ScoreRule::Standardized(DEFAULT_Z),
        };
        let weight = |k: &str, v: &str| -> Result<f32, String> {
            v.parse::<f32>().ok().filter(|x| x.is_finite() && *x > 0.0).ok_or(format!("{s:?}: {k}={v} is not a positive number"))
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
                Some(("fused", v)) => spec.score = ScoreRule::Fused(weight("fused", v)?),
                Some(("z", v)) => spec.score = ScoreRule::Standardized(weight("z", v)?),
                None if p == "lex" => spec.score = ScoreRule::Lexicographic,
                None if p == "f" => spec.model = ModelKind::Fundamental,
                None if p == "h" => spec.model = ModelKind::Homography,
                _ => return Err(format!("{s:?}: unknown option {p:?} (k=, n=, min=, px=, f, z=, fused=, lex)")),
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
        for s in ["rerank(xfeat;k=100)", "rerank(xfeat;k=50;n=2048;min=20;f)", "rerank(effnet-lite0;k=100;px=8;fused=0.5)", "rerank(xfeat;k=100;lex)", "rerank(xfeat;k=100;z=4)"] {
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
        assert!("rerank(xfeat;z=0)".parse::<RerankSpec>().is_err());
        assert_eq!("rerank(xfeat;k=100;z=6)".parse::<RerankSpec>().unwrap().to_string(), "rerank(xfeat;k=100)");
        assert!(matches!(r.config(0).score, RerankScore::Standardized { min_inliers: 15, saturation: 100, .. }));
    }
}
