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
//! * reduction: `none`, `pca(D)`, `pca-w(D)` (whitened), and for SPVP `patch-pca(D)` /
//!   `patch-pca-w(D)` (one PCA per pyramid patch, D each, as in the paper).
//!
//! A bare method name selects documented defaults ([`PipelineSpec::preset`]).

use crate::error::{PoolError, Result};
use crate::methods::PoolingMethod;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Which map of the backbone the local features come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Layer {
    S16,
    S8,
    Keypoints,
}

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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Reduction {
    None,
    Pca { dim: usize, whiten: bool },
    PatchPca { dim: usize, whiten: bool },
}

/// A whole pipeline: image -> local features -> pooled -> reduced descriptor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PipelineSpec {
    pub backbone: String,
    pub layer: Layer,
    pub selection: Selection,
    pub local: LocalTransform,
    pub pooling: PoolingMethod,
    /// Codebook size (used only by methods with a codebook).
    pub k: usize,
    pub reduction: Reduction,
}

fn perr(input: &str, reason: impl Into<String>) -> PoolError {
    PoolError::Parse { input: input.to_string(), reason: reason.into() }
}

/// Default codebook size (the paper's 256 words).
pub const DEFAULT_K: usize = 256;

impl PipelineSpec {
    /// The defaults behind a bare method name, on `effnet-lite0`:
    /// codebook methods use DELF-style features (`top1000/pca40`), codebook-free ones pool the raw
    /// stride-16 activations of every location; SPVP and VLAD-family outputs are PCA-whitened to
    /// 2048 (the paper's largest reduction), the others are left as they are.
    pub fn preset(method: PoolingMethod) -> PipelineSpec {
        let codebook = method.needs_codebook();
        let reduction = match method {
            PoolingMethod::Spvp { .. } | PoolingMethod::Vlad | PoolingMethod::NetVladSoft { .. } | PoolingMethod::Mop { .. } => {
                Reduction::Pca { dim: 2048, whiten: true }
            }
            _ => Reduction::None,
        };
        PipelineSpec {
            backbone: "effnet-lite0".into(),
            layer: Layer::S16,
            selection: if codebook { Selection::TopK(1000) } else { Selection::All },
            local: if codebook { LocalTransform::Pca(40) } else { LocalTransform::Raw },
            pooling: method,
            k: DEFAULT_K,
            reduction,
        }
    }

    /// Whether a codebook is trained for this pipeline.
    pub fn needs_codebook(&self) -> bool {
        self.pooling.needs_codebook()
    }
}

fn parse_local(s: &str, input: &str, spec_backbone: &str) -> Result<(Layer, Selection, LocalTransform)> {
    let parts: Vec<&str> = s.split('/').map(str::trim).collect();
    let layer = match parts.get(1).copied() {
        None => {
            if spec_backbone == "xfeat" {
                Layer::Keypoints
            } else {
                Layer::S16
            }
        }
        Some("s16") => Layer::S16,
        Some("s8") => Layer::S8,
        Some("kp") => Layer::Keypoints,
        Some(other) => return Err(perr(input, format!("unknown layer {other:?} (s16, s8 or kp)"))),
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
    match (spec_backbone, layer) {
        ("xfeat", Layer::S16) => return Err(perr(input, "xfeat has no s16 map (use s8 or kp)")),
        (b, Layer::S8 | Layer::Keypoints) if b != "xfeat" => return Err(perr(input, format!("{b} features come from s16"))),
        _ => {}
    }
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
    let dim: usize = arg.trim_end_matches(')').trim().parse().map_err(|_| perr(input, format!("bad reduction dimension in {s:?}")))?;
    Ok(match name.trim() {
        "pca" => Reduction::Pca { dim, whiten: false },
        "pca-w" => Reduction::Pca { dim, whiten: true },
        "patch-pca" => Reduction::PatchPca { dim, whiten: false },
        "patch-pca-w" => Reduction::PatchPca { dim, whiten: true },
        other => return Err(perr(input, format!("unknown reduction {other:?} (none, pca, pca-w, patch-pca, patch-pca-w)"))),
    })
}

impl FromStr for PipelineSpec {
    type Err = PoolError;

    fn from_str(input: &str) -> Result<Self> {
        let stages: Vec<&str> = input.split('|').map(str::trim).collect();
        if stages.len() == 1 {
            let method: PoolingMethod = stages[0].parse()?;
            return Ok(PipelineSpec::preset(method));
        }
        if stages.len() != 3 {
            return Err(perr(input, "expected `local features | pooling | reduction`"));
        }
        let backbone = stages[0].split('/').next().unwrap_or("").trim().to_string();
        if !["effnet-lite0", "effnet-lite2", "xfeat"].contains(&backbone.as_str()) {
            return Err(perr(input, format!("unknown backbone {backbone:?} (effnet-lite0, effnet-lite2, xfeat)")));
        }
        let (layer, selection, local) = parse_local(stages[0], input, &backbone)?;
        let (method, k) = split_k(stages[1], input)?;
        let pooling: PoolingMethod = method.parse()?;
        let reduction = parse_reduction(stages[2], input)?;
        if matches!(reduction, Reduction::PatchPca { .. }) && !matches!(pooling, PoolingMethod::Spvp { .. }) {
            return Err(perr(input, "patch-pca applies to spvp only"));
        }
        let k = k.unwrap_or(DEFAULT_K);
        if pooling.needs_codebook() && k < 2 {
            return Err(perr(input, "a codebook needs k >= 2 words"));
        }
        Ok(PipelineSpec { backbone, layer, selection, local, pooling, k, reduction })
    }
}

impl fmt::Display for PipelineSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let layer = match self.layer {
            Layer::S16 => "s16",
            Layer::S8 => "s8",
            Layer::Keypoints => "kp",
        };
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
            Reduction::Pca { dim, whiten } => format!("{}({dim})", if whiten { "pca-w" } else { "pca" }),
            Reduction::PatchPca { dim, whiten } => format!("{}({dim})", if whiten { "patch-pca-w" } else { "patch-pca" }),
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
        ] {
            let p: PipelineSpec = s.parse().unwrap();
            assert_eq!(p.to_string(), s);
            assert_eq!(p.to_string().parse::<PipelineSpec>().unwrap(), p);
        }
    }

    #[test]
    fn bare_names_use_presets() {
        let p: PipelineSpec = "spvp".parse().unwrap();
        assert_eq!(p.to_string(), "effnet-lite0/s16/top1000/pca40 | spvp(1,2,4;k=256) | pca-w(2048)");
        let g: PipelineSpec = "gem".parse().unwrap();
        assert_eq!(g.to_string(), "effnet-lite0/s16/all/raw | gem(p=3) | none");
    }

    #[test]
    fn bad_specs_are_errors() {
        for s in [
            "resnet/s16/top10/pca40 | vlad | none",
            "xfeat/s16/top10/pca40 | vlad | none",
            "effnet-lite0/s16/top10/pca40 | gem | patch-pca(64)",
            "effnet-lite0/s16/topX/pca40 | vlad | none",
            "effnet-lite0 | vlad",
            "nonsense",
        ] {
            assert!(s.parse::<PipelineSpec>().is_err(), "{s} must be refused");
        }
    }
}
