//! Naming a whole description pipeline in one short, readable string — the same words on the command
//! line, inside the model artefact and in reports (like FAISS's index-factory strings):
//!
//! ```text
//! effnet-lite0/s16/top1000/pca40 | spvp(1,2,4;k=256) | pca-w(2048)
//! <backbone>/<layer>/<selection>/<local> | <pooling>[;k=<words>] | <reduction>
//! ```
//!
//! * layer: `s16` (EfficientNet stride-16 map), `s8` (XFeat dense stride-8 map), `kp` (XFeat
//!   keypoints);
//! * selection: `top<K>` (highest-scoring K locations) or `all`;
//! * local: `pca<D>` (L2, PCA to D, L2 — the paper's 40), `l2` (L2 only) or `raw` (activations as
//!   they are, what MAC/SPoC/GeM expect);
//! * pooling: any [`PoolingMethod`] (`spvp(1,2,4)`, `vlad`, `gem(p=3)`, ...), with the codebook size
//!   `k=` inside its parentheses for the methods that use a codebook;
//! * reduction: `none`, `pca(D)`, `pca-w(D)` (whitened), `pca-w(D;p=0.5)` (whitening power p:
//!   coordinates scaled by eigenvalue^(-p/2)), and for SPVP `patch-pca(D)` / `patch-pca-w(D)`
//!   (one PCA per pyramid patch, D each, as in the paper).
//!
//! A bare name picks a named preset ([`PRESETS`], as hloc names its configurations); a preset
//! name with a pooling term's arguments (`spvp(1,2;k=64)`, `vlad(k=16)`) keeps the preset's other
//! stages.

use crate::error::{PoolError, Result};
use crate::methods::PoolingMethod;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
pub use vpr_core::{BackboneKind, ExtractConfig, Layer, Mode};

/// How many locations are kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Selection {
    TopK(usize),
    All,
}

/// What is done to each local descriptor before pooling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LocalTransform {
    Raw,
    L2,
    Pca(usize),
}

/// Dimension reduction of the pooled vector.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Reduction {
    None,
    /// `whiten` is the whitening power: 0 plain PCA, 1 full whitening, 0.5 square-root.
    Pca { dim: usize, whiten: f32 },
    PatchPca { dim: usize, whiten: f32 },
}

impl Reduction {
    /// The output dimension asked for, if any.
    pub fn dim(&self) -> Option<usize> {
        match *self {
            Reduction::None => None,
            Reduction::Pca { dim, .. } | Reduction::PatchPca { dim, .. } => Some(dim),
        }
    }

    /// The whitening power (0 when not whitening or not reducing).
    pub fn whitening(&self) -> f32 {
        match *self {
            Reduction::None => 0.0,
            Reduction::Pca { whiten, .. } | Reduction::PatchPca { whiten, .. } => whiten,
        }
    }
}

/// A whole pipeline: image -> local features -> pooled -> reduced descriptor. It serialises as
/// its canonical string, so a file that records a pipeline holds one source of truth.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineSpec {
    pub backbone: BackboneKind,
    pub layer: Layer,
    pub selection: Selection,
    pub local: LocalTransform,
    pub pooling: PoolingMethod,
    /// Codebook size (used only by methods with a codebook).
    pub k: usize,
    pub reduction: Reduction,
}

impl Serialize for PipelineSpec {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for PipelineSpec {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

fn perr(input: &str, reason: impl Into<String>) -> PoolError {
    PoolError::Parse { input: input.to_string(), reason: reason.into() }
}

/// Default codebook size (the paper's 256 words).
pub const DEFAULT_K: usize = 256;

/// A named pipeline.
#[derive(Debug, Clone, Copy)]
pub struct Preset {
    pub name: &'static str,
    pub pipeline: &'static str,
    pub about: &'static str,
}

/// Every named pipeline, the one table behind bare names on the command line, in reports and in
/// `--help`. Codebook methods use DELF-style features (top 1000 stride-16 cells, PCA to 64-D,
/// 256 words) and square-root whitening; codebook-free ones pool the raw stride-16 activations of
/// every location. `spvp-paper` is the paper's configuration as published.
///
/// The defaults were chosen on leave-one-out Street View (Cambridge, 2,048 views, 25 m, R@1):
/// 64-D local features beat 40-D for both SPVP (82.9 vs 81.8) and VLAD (80.3 vs 78.9); whitening
/// power 0.5 beats full whitening (SPVP (1,2) 81.3 vs 80.3 unwhitened, VLAD 78.9 vs 78.1; full
/// whitening to 2048 was below both); the 4x4 level adds nothing once levels weigh the same
/// (81.8 either way) and costs 4x the pooled width, so the preset pyramid is whole image + 2x2.
pub const PRESETS: &[Preset] = &[
    Preset {
        name: "spvp",
        pipeline: "effnet-lite0/s16/top1000/pca64 | spvp(1,2,lw=equal;k=256) | pca-w(2048;p=0.5)",
        about: "SPVP: VLAD of the whole image and its 2x2 patches, levels weighted alike, concatenated, PCA-whitened (power 0.5)",
    },
    Preset {
        name: "spvp-paper",
        pipeline: "effnet-lite0/s16/top1000/pca40 | spvp(1,2,4;k=256) | pca-w(2048)",
        about: "the paper's SPVP as published: 40-D local features, whole image + 2x2 + 4x4 patches (215,040-D), fully whitened",
    },
    Preset {
        name: "vlad",
        pipeline: "effnet-lite0/s16/top1000/pca64 | vlad(k=256) | pca-w(2048;p=0.5)",
        about: "VLAD (Jégou et al. 2010) with intra- and power-normalisation, PCA-whitened (power 0.5)",
    },
    Preset {
        name: "netvlad-soft",
        pipeline: "effnet-lite0/s16/top1000/pca64 | netvlad-soft(alpha=100;k=256) | pca-w(2048;p=0.5)",
        about: "NetVLAD's soft-assignment aggregation on a fixed codebook, PCA-whitened (power 0.5)",
    },
    Preset {
        name: "mop",
        pipeline: "effnet-lite0/s16/top1000/pca64 | mop(1,2,4;k=256) | pca-w(2048;p=0.5)",
        about: "multi-scale orderless pooling (Gong et al. 2014): patch VLADs summed per level",
    },
    Preset {
        name: "bow",
        pipeline: "effnet-lite0/s16/top1000/pca64 | bow(k=256) | none",
        about: "bag of visual words with TF-IDF",
    },
    Preset { name: "gem", pipeline: "effnet-lite0/s16/all/raw | gem(p=3) | none", about: "generalised-mean pooling" },
    Preset { name: "spoc", pipeline: "effnet-lite0/s16/all/raw | spoc | none", about: "sum pooling" },
    Preset { name: "mac", pipeline: "effnet-lite0/s16/all/raw | mac | none", about: "max pooling" },
    Preset { name: "rmac", pipeline: "effnet-lite0/s16/all/raw | rmac(l=3) | none", about: "regional max pooling" },
];

/// The preset called `name`.
pub fn preset(name: &str) -> Option<&'static Preset> {
    PRESETS.iter().find(|p| p.name == name)
}

impl PipelineSpec {
    /// The preset of a pooling method's name (see [`PRESETS`]), with the method's own parameters.
    pub fn preset(method: PoolingMethod) -> PipelineSpec {
        let p = preset(method.name()).expect("every pooling method has a preset");
        let mut spec: PipelineSpec = p.pipeline.parse().expect("presets parse");
        spec.pooling = method;
        spec
    }

    /// Whether a codebook is trained for this pipeline.
    pub fn needs_codebook(&self) -> bool {
        self.pooling.needs_codebook()
    }

    /// How the backbone must extract local features for this pipeline.
    pub fn extract_config(&self, max_side: u32) -> ExtractConfig {
        ExtractConfig {
            top_k: match self.selection {
                Selection::TopK(k) => k,
                Selection::All => usize::MAX,
            },
            max_side,
            mode: self.layer.mode(),
            normalize: self.local != LocalTransform::Raw,
            upscale_to: None,
        }
    }

    /// This pipeline on another backbone; the layer follows the backbone (EfficientNets have
    /// `s16`, XFeat `kp` or `s8`), so presets work for every backbone.
    pub fn for_backbone(&self, backbone: BackboneKind) -> PipelineSpec {
        let mut s = self.clone();
        s.backbone = backbone;
        s.layer = backbone.layer_or_default(self.layer);
        s
    }
}

fn parse_local(s: &str, input: &str, backbone: BackboneKind) -> Result<(Layer, Selection, LocalTransform)> {
    let parts: Vec<&str> = s.split('/').map(str::trim).collect();
    let layer = match parts.get(1).copied() {
        None => backbone.default_layer(),
        Some(l) => Layer::parse(l).ok_or_else(|| perr(input, format!("unknown layer {l:?} (s16, s8 or kp)")))?,
    };
    let selection = match parts.get(2).copied() {
        None => Selection::TopK(1000),
        Some("all") => Selection::All,
        Some(t) if t.starts_with("top") => Selection::TopK(t[3..].parse().map_err(|_| perr(input, format!("bad selection {t:?}")))?),
        Some(other) => return Err(perr(input, format!("unknown selection {other:?} (topK or all)"))),
    };
    let local = match parts.get(3).copied() {
        None => LocalTransform::Pca(40),
        Some("raw") => LocalTransform::Raw,
        Some("l2") => LocalTransform::L2,
        Some(t) if t.starts_with("pca") => LocalTransform::Pca(t[3..].parse().map_err(|_| perr(input, format!("bad local PCA {t:?}")))?),
        Some(other) => return Err(perr(input, format!("unknown local transform {other:?} (pcaD, l2 or raw)"))),
    };
    if parts.len() > 4 {
        return Err(perr(input, "too many '/' parts in the local-feature stage"));
    }
    backbone.check_layer(layer).map_err(|e| perr(input, e))?;
    Ok((layer, selection, local))
}

/// Split `k=N` out of a pooling term: `spvp(1,2,4;k=256)` -> (`spvp(1,2,4)`, Some(256)).
fn split_k(term: &str, input: &str) -> Result<(String, Option<usize>)> {
    let Some(open) = term.find('(') else { return Ok((term.to_string(), None)) };
    let close = term.rfind(')').ok_or_else(|| perr(input, "unbalanced parentheses"))?;
    let inner = &term[open + 1..close];
    let mut k = None;
    let mut rest = Vec::new();
    for part in inner.split(';').flat_map(|p| if p.contains("k=") { p.split(',').collect::<Vec<_>>() } else { vec![p] }) {
        let part = part.trim();
        if let Some(v) = part.strip_prefix("k=") {
            k = Some(v.parse().map_err(|_| perr(input, format!("bad codebook size {v:?}")))?);
        } else if !part.is_empty() {
            rest.push(part);
        }
    }
    let name = &term[..open];
    Ok((if rest.is_empty() { name.to_string() } else { format!("{name}({})", rest.join(",")) }, k))
}

fn parse_reduction(s: &str, input: &str) -> Result<Reduction> {
    let s = s.trim();
    if s == "none" {
        return Ok(Reduction::None);
    }
    let (name, arg) = s.split_once('(').ok_or_else(|| perr(input, format!("bad reduction {s:?}")))?;
    let mut args = arg.trim_end_matches(')').split(';').map(str::trim);
    let dim: usize = args.next().unwrap_or("").parse().map_err(|_| perr(input, format!("bad reduction dimension in {s:?}")))?;
    let mut power = None;
    for a in args {
        match a.split_once('=') {
            Some(("p", v)) => {
                let p: f32 = v.trim().parse().map_err(|_| perr(input, format!("bad whitening power in {s:?}")))?;
                if !(p > 0.0 && p <= 1.0) {
                    return Err(perr(input, format!("the whitening power p must be in (0, 1], got {p} in {s:?}")));
                }
                power = Some(p);
            }
            _ => return Err(perr(input, format!("unknown reduction argument {a:?} in {s:?} (pca-w(D;p=0.5) sets the whitening power)"))),
        }
    }
    let whitened = |w: bool| -> Result<f32> {
        match (w, power) {
            (true, p) => Ok(p.unwrap_or(1.0)),
            (false, None) => Ok(0.0),
            (false, Some(_)) => Err(perr(input, format!("a whitening power needs a whitening reduction (pca-w, patch-pca-w) in {s:?}"))),
        }
    };
    Ok(match name.trim() {
        "pca" => Reduction::Pca { dim, whiten: whitened(false)? },
        "pca-w" => Reduction::Pca { dim, whiten: whitened(true)? },
        "patch-pca" => Reduction::PatchPca { dim, whiten: whitened(false)? },
        "patch-pca-w" => Reduction::PatchPca { dim, whiten: whitened(true)? },
        other => return Err(perr(input, format!("unknown reduction {other:?} (none, pca, pca-w, patch-pca, patch-pca-w)"))),
    })
}

/// `pca(D)`, `pca-w(D)` or `pca-w(D;p=P)` (and the patch- forms).
fn format_reduction(name: &str, dim: usize, whiten: f32) -> String {
    if whiten == 0.0 {
        format!("{name}({dim})")
    } else if whiten == 1.0 {
        format!("{name}-w({dim})")
    } else {
        format!("{name}-w({dim};p={whiten})")
    }
}

impl FromStr for PipelineSpec {
    type Err = PoolError;

    fn from_str(input: &str) -> Result<Self> {
        let stages: Vec<&str> = input.split('|').map(str::trim).collect();
        if stages.len() == 1 {
            return from_preset(input);
        }
        if stages.len() != 3 {
            return Err(perr(input, "expected `local features | pooling | reduction` or a preset name"));
        }
        let backbone: BackboneKind =
            stages[0].split('/').next().unwrap_or("").parse().map_err(|e: String| perr(input, e))?;
        let (layer, selection, local) = parse_local(stages[0], input, backbone)?;
        let (method, k) = split_k(stages[1], input)?;
        let pooling: PoolingMethod = method.parse()?;
        let reduction = parse_reduction(stages[2], input)?;
        if matches!(reduction, Reduction::PatchPca { .. }) && !matches!(pooling, PoolingMethod::Spvp { .. }) {
            return Err(perr(input, "patch-pca applies to spvp only"));
        }
        if k.is_some() && !pooling.needs_codebook() {
            return Err(perr(input, format!("{} has no codebook; k= does not apply", pooling.name())));
        }
        let k = k.unwrap_or(DEFAULT_K);
        if pooling.needs_codebook() && k < 2 {
            return Err(perr(input, "a codebook needs k >= 2 words"));
        }
        Ok(PipelineSpec { backbone, layer, selection, local, pooling, k, reduction })
    }
}

/// A preset name, optionally with the arguments of its pooling term: `spvp`, `vlad(k=16)`,
/// `spvp(1,2;k=64)`, `gem(p=4)` — the preset's other stages are kept.
fn from_preset(input: &str) -> Result<PipelineSpec> {
    let term = input.trim();
    // A preset's own name stands for its whole pipeline, including its pooling arguments
    // (`spvp` is not the same as a bare `spvp(...)` term with default arguments).
    if let Some(p) = preset(term) {
        return p.pipeline.parse();
    }
    let (method, k) = split_k(term, input)?;
    let pooling: PoolingMethod = method.parse().map_err(|_| {
        let names: Vec<&str> = PRESETS.iter().map(|p| p.name).collect();
        perr(input, format!("not a pipeline string and not a preset name (presets: {})", names.join(", ")))
    })?;
    let mut spec = PipelineSpec::preset(pooling);
    if let Some(k) = k {
        if !spec.needs_codebook() {
            return Err(perr(input, format!("{} has no codebook; k= does not apply", spec.pooling.name())));
        }
        if k < 2 {
            return Err(perr(input, "a codebook needs k >= 2 words"));
        }
        spec.k = k;
    }
    Ok(spec)
}

impl fmt::Display for PipelineSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let layer = self.layer.name();
        let sel = match self.selection {
            Selection::TopK(k) => format!("top{k}"),
            Selection::All => "all".into(),
        };
        let local = match self.local {
            LocalTransform::Raw => "raw".into(),
            LocalTransform::L2 => "l2".into(),
            LocalTransform::Pca(d) => format!("pca{d}"),
        };
        let method = self.pooling.to_string();
        let pooling = if self.needs_codebook() {
            match method.strip_suffix(')') {
                Some(head) => format!("{head};k={})", self.k),
                None => format!("{method}(k={})", self.k),
            }
        } else {
            method
        };
        let red = match self.reduction {
            Reduction::None => "none".into(),
            Reduction::Pca { dim, whiten } => format_reduction("pca", dim, whiten),
            Reduction::PatchPca { dim, whiten } => format_reduction("patch-pca", dim, whiten),
        };
        write!(f, "{}/{layer}/{sel}/{local} | {pooling} | {red}", self.backbone)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips() {
        for s in [
            "effnet-lite0/s16/top1000/pca40 | spvp(1,2,4;k=256) | pca-w(2048)",
            "effnet-lite2/s16/all/raw | gem(p=3) | none",
            "xfeat/kp/top1000/pca40 | vlad(k=64) | pca(256)",
            "xfeat/s8/top500/l2 | mop(1,2,4;k=128) | pca-w(512)",
            "effnet-lite0/s16/top1000/pca40 | spvp(1,2;k=256) | patch-pca-w(256)",
            "effnet-lite0/s16/top1000/pca40 | spvp(1,2;k=256) | pca-w(1024;p=0.5)",
        ] {
            let p: PipelineSpec = s.parse().unwrap();
            assert_eq!(p.to_string(), s);
            assert_eq!(p.to_string().parse::<PipelineSpec>().unwrap(), p);
        }
    }

    #[test]
    fn bare_names_use_presets() {
        let p: PipelineSpec = "spvp".parse().unwrap();
        assert_eq!(p.to_string(), "effnet-lite0/s16/top1000/pca64 | spvp(1,2,lw=equal;k=256) | pca-w(2048;p=0.5)");
        let paper: PipelineSpec = "spvp-paper".parse().unwrap();
        assert_eq!(paper.to_string(), "effnet-lite0/s16/top1000/pca40 | spvp(1,2,4;k=256) | pca-w(2048)");
        let g: PipelineSpec = "gem".parse().unwrap();
        assert_eq!(g.to_string(), "effnet-lite0/s16/all/raw | gem(p=3) | none");
    }

    #[test]
    fn presets_with_arguments_and_other_backbones() {
        let v: PipelineSpec = "vlad(k=16)".parse().unwrap();
        assert_eq!(v.to_string(), "effnet-lite0/s16/top1000/pca64 | vlad(k=16) | pca-w(2048;p=0.5)");
        // A pooling term replaces the preset's pooling and keeps its other stages.
        let s: PipelineSpec = "spvp(1,2,4;k=32)".parse().unwrap();
        assert_eq!(s.to_string(), "effnet-lite0/s16/top1000/pca64 | spvp(1,2,4;k=32) | pca-w(2048;p=0.5)");
        assert!("gem(k=3)".parse::<PipelineSpec>().is_err());
        for p in PRESETS {
            let spec: PipelineSpec = p.name.parse().unwrap();
            assert_eq!(spec.to_string(), p.pipeline, "preset {} is canonical", p.name);
        }
        let gem: PipelineSpec = "gem".parse().unwrap();
        let x = gem.for_backbone(BackboneKind::Xfeat);
        assert_eq!(x.to_string(), "xfeat/kp/all/raw | gem(p=3) | none");
        assert_eq!(x.to_string().parse::<PipelineSpec>().unwrap(), x);
        assert_eq!(x.extract_config(640).mode, Mode::Sparse);
    }

    #[test]
    fn bad_specs_are_errors() {
        for s in [
            "resnet/s16/top10/pca40 | vlad | none",
            "xfeat/s16/top10/pca40 | vlad | none",
            "effnet-lite0/s16/top10/pca40 | gem | patch-pca(64)",
            "effnet-lite0/s16/topX/pca40 | vlad | none",
            "effnet-lite0/s16/top10/pca40 | vlad | pca(64;p=0.5)",
            "effnet-lite0/s16/top10/pca40 | vlad | pca-w(64;p=0)",
            "effnet-lite0/s16/top10/pca40 | vlad | pca-w(64;q=1)",
            "effnet-lite0 | vlad",
            "nonsense",
        ] {
            assert!(s.parse::<PipelineSpec>().is_err(), "{s} must be refused");
        }
    }
}
