//! [`PoolingMethod`]: a pooling method named by a short string, so command
//! lines and experiment configs can say `gem(p=3)` or `spvp(1,2,4)`.
//!
//! Grammar: `name` or `name(arg, ...)`, case-insensitive, spaces ignored.
//!
//! | string                    | method                         | defaults       |
//! |---------------------------|--------------------------------|----------------|
//! | `mac`                     | [`mac`]                        |                |
//! | `spoc`                    | [`spoc`]                       |                |
//! | `gem(p=3)` / `gem(3)`     | [`gem`]                        | p = 3          |
//! | `rmac(l=3)` / `rmac(3)`   | [`rmac`] (needs the dense map) | 3 levels       |
//! | `bow`                     | [`bow`] (TF-IDF if an IDF is given) |           |
//! | `vlad(pow=0.3,rn,nointra)`| [`vlad`]                       | all norm steps, √, plain residuals |
//! | `netvlad-soft(alpha=100)` | [`netvlad_soft`]               | alpha = 100, NetVLAD norm |
//! | `mop(1,2,4)`              | [`mop`]                        | levels 1,2,4, sum |
//! | `spvp(1,2,4,lw=equal,...)`| [`spvp`]                       | levels 1,2,4, patch weights |
//!
//! VLAD-family options (on `vlad` and `spvp`): `pow=A` power-normalisation exponent (0.5 is the
//! signed square root; smaller flattens bursts more), `rn` residual normalisation (each residual
//! scaled to unit length before summing: repeated structures cannot dominate a word), `nointra`
//! no intra-normalisation. SPVP's level weights: `lw=patch` (default: every patch block unit
//! norm, so the 4x4 level carries 16/21 of the similarity), `lw=equal` (each level the same
//! energy), or `lw=1:0.5:0.25` (one factor per level).
//!
//! `Display` prints the canonical form (always with parameters, e.g.
//! `gem(p=3)`, `rmac(l=3)`), which parses back to the same value.
//!
//! [`mac`]: fn@crate::methods::mac
//! [`spoc`]: fn@crate::methods::spoc
//! [`gem`]: fn@crate::methods::gem
//! [`rmac`]: fn@crate::methods::rmac
//! [`bow`]: fn@crate::methods::bow
//! [`vlad`]: fn@crate::methods::vlad
//! [`netvlad_soft`]: fn@crate::methods::netvlad_soft
//! [`mop`]: fn@crate::methods::mop
//! [`spvp`]: fn@crate::methods::spvp

use std::fmt;
use std::str::FromStr;

use ndarray::ArrayView3;
use serde::{Deserialize, Serialize};

use crate::error::{PoolError, Result};
use vpr_linalg::Codebook;
use crate::local::LocalFeatures;
use crate::methods::bow::{bow, Idf};
use crate::methods::global::{gem, mac, spoc, GemInput};
use crate::methods::pyramid::{mop, spvp, LevelWeights, MopConfig, SpvpConfig, DEFAULT_LEVELS};
use crate::methods::rmac::{rmac, DEFAULT_RMAC_LEVELS};
use crate::methods::vlad::{netvlad_soft, vlad, VladNorm, DEFAULT_NETVLAD_ALPHA};

/// Default GeM exponent (Radenović et al.).
pub const DEFAULT_GEM_P: f32 = 3.0;

/// The VLAD normalisation options a pipeline string can set (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VladVariant {
    /// Power-normalisation exponent.
    pub alpha: f32,
    pub intra: bool,
    /// Residual normalisation.
    pub residual: bool,
}

impl Default for VladVariant {
    fn default() -> Self {
        VladVariant { alpha: 0.5, intra: true, residual: false }
    }
}

impl VladVariant {
    pub fn norm(&self) -> VladNorm {
        VladNorm { intra: self.intra, alpha: self.alpha, residual: self.residual, ..VladNorm::default() }
    }

    /// The non-default options, in canonical order.
    fn args(&self) -> Vec<String> {
        let d = VladVariant::default();
        let mut out = Vec::new();
        if self.alpha != d.alpha {
            out.push(format!("pow={}", self.alpha));
        }
        if !self.intra {
            out.push("nointra".into());
        }
        if self.residual {
            out.push("rn".into());
        }
        out
    }

    /// Applies one option; false if `arg` is not a VLAD option.
    fn apply(&mut self, arg: &str) -> std::result::Result<bool, String> {
        match arg.split_once('=') {
            Some(("pow", v)) => {
                self.alpha = v.parse::<f32>().ok().filter(|a| a.is_finite() && *a > 0.0 && *a <= 1.0).ok_or(format!("pow={v}: an exponent in (0, 1]"))?;
                Ok(true)
            }
            None if arg == "rn" => {
                self.residual = true;
                Ok(true)
            }
            None if arg == "nointra" => {
                self.intra = false;
                Ok(true)
            }
            _ => Ok(false),
        }
    }
}

/// A pooling method with its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum PoolingMethod {
    Mac,
    Spoc,
    Gem { p: f32 },
    Rmac { levels: usize },
    Bow,
    Vlad { variant: VladVariant },
    NetVladSoft { alpha: f32 },
    Mop { levels: Vec<usize> },
    /// `soft`: features near a patch border vote for the neighbouring patches too (bilinear
    /// weights on the patch grid), so a small shift of the view moves a feature's vote
    /// gradually instead of all at once.
    Spvp {
        levels: Vec<usize>,
        weights: LevelWeights,
        variant: VladVariant,
        #[serde(default)]
        soft: bool,
    },
}

/// Everything a pooling method may need for one image. Only `features` is
/// always required; `dense` is needed by R-MAC, `codebook` by BoW and the
/// VLAD family, `idf` is optional for BoW.
#[derive(Debug, Clone, Copy)]
pub struct PoolInput<'a> {
    pub features: &'a LocalFeatures,
    /// The dense `(C, H, W)` map the features came from.
    pub dense: Option<ArrayView3<'a, f32>>,
    pub codebook: Option<&'a Codebook>,
    pub idf: Option<&'a Idf>,
    /// Sign handling for GeM; [`PoolInput::new`] detects it from the data.
    pub gem_input: GemInput,
}

impl<'a> PoolInput<'a> {
    /// Input with only local features (GeM sign handling detected).
    pub fn new(features: &'a LocalFeatures) -> Self {
        Self { features, dense: None, codebook: None, idf: None, gem_input: GemInput::detect(features) }
    }

    /// Adds a codebook.
    pub fn with_codebook(mut self, codebook: &'a Codebook) -> Self {
        self.codebook = Some(codebook);
        self
    }

    /// Adds IDF weights (BoW).
    pub fn with_idf(mut self, idf: &'a Idf) -> Self {
        self.idf = Some(idf);
        self
    }

    /// Adds the dense map (R-MAC).
    pub fn with_dense(mut self, dense: ArrayView3<'a, f32>) -> Self {
        self.dense = Some(dense);
        self
    }
}

impl PoolingMethod {
    /// Every method with default parameters, in the order of the module table.
    pub fn all_defaults() -> Vec<PoolingMethod> {
        vec![
            PoolingMethod::Mac,
            PoolingMethod::Spoc,
            PoolingMethod::Gem { p: DEFAULT_GEM_P },
            PoolingMethod::Rmac { levels: DEFAULT_RMAC_LEVELS },
            PoolingMethod::Bow,
            PoolingMethod::Vlad { variant: VladVariant::default() },
            PoolingMethod::NetVladSoft { alpha: DEFAULT_NETVLAD_ALPHA },
            PoolingMethod::Mop { levels: DEFAULT_LEVELS.to_vec() },
            PoolingMethod::spvp(&DEFAULT_LEVELS),
        ]
    }

    /// Whether [`PoolingMethod::pool`] needs `PoolInput::codebook`.
    pub fn needs_codebook(&self) -> bool {
        matches!(
            self,
            PoolingMethod::Bow
                | PoolingMethod::Vlad { .. }
                | PoolingMethod::NetVladSoft { .. }
                | PoolingMethod::Mop { .. }
                | PoolingMethod::Spvp { .. }
        )
    }

    /// Length of the descriptor for local features of dimension `d` and a
    /// `k`-word codebook (`k` is ignored by codebook-free methods).
    pub fn output_dim(&self, d: usize, k: usize) -> usize {
        match self {
            PoolingMethod::Mac | PoolingMethod::Spoc | PoolingMethod::Gem { .. } | PoolingMethod::Rmac { .. } => d,
            PoolingMethod::Bow => k,
            PoolingMethod::Vlad { .. } | PoolingMethod::NetVladSoft { .. } => k * d,
            PoolingMethod::Mop { levels } => levels.len() * k * d,
            PoolingMethod::Spvp { levels, .. } => levels.iter().map(|g| g * g).sum::<usize>() * k * d,
        }
    }

    /// Pools one image.
    pub fn pool(&self, input: &PoolInput<'_>) -> Result<Vec<f32>> {
        let f = input.features;
        let cb = || {
            input.codebook.ok_or(PoolError::MissingInput { method: self.name(), what: "a codebook" })
        };
        match self {
            PoolingMethod::Mac => mac(f),
            PoolingMethod::Spoc => spoc(f),
            PoolingMethod::Gem { p } => gem(f, *p, input.gem_input),
            PoolingMethod::Rmac { levels } => {
                let dense = input
                    .dense
                    .ok_or(PoolError::MissingInput { method: "rmac", what: "the dense (C, H, W) feature map" })?;
                rmac(dense, *levels)
            }
            PoolingMethod::Bow => bow(f, cb()?, input.idf),
            PoolingMethod::Vlad { variant } => vlad(f, cb()?, variant.norm()),
            PoolingMethod::NetVladSoft { alpha } => netvlad_soft(f, cb()?, *alpha, VladNorm::netvlad()),
            PoolingMethod::Mop { levels } => mop(f, cb()?, &MopConfig::with_levels(levels)),
            PoolingMethod::Spvp { levels, weights, variant, soft } => {
                let cfg = SpvpConfig { levels: levels.clone(), norm: variant.norm(), weights: weights.clone(), soft: *soft, ..SpvpConfig::default() };
                spvp(f, cb()?, &cfg)
            }
        }
    }

    /// SPVP over `levels` with the paper's defaults (patch weights, square-root power, plain
    /// residuals).
    pub fn spvp(levels: &[usize]) -> PoolingMethod {
        PoolingMethod::Spvp { levels: levels.to_vec(), weights: LevelWeights::Patch, variant: VladVariant::default(), soft: false }
    }

    /// Plain VLAD.
    pub fn vlad() -> PoolingMethod {
        PoolingMethod::Vlad { variant: VladVariant::default() }
    }

    /// Canonical name without parameters.
    pub fn name(&self) -> &'static str {
        match self {
            PoolingMethod::Mac => "mac",
            PoolingMethod::Spoc => "spoc",
            PoolingMethod::Gem { .. } => "gem",
            PoolingMethod::Rmac { .. } => "rmac",
            PoolingMethod::Bow => "bow",
            PoolingMethod::Vlad { .. } => "vlad",
            PoolingMethod::NetVladSoft { .. } => "netvlad-soft",
            PoolingMethod::Mop { .. } => "mop",
            PoolingMethod::Spvp { .. } => "spvp",
        }
    }
}

fn join(levels: &[usize]) -> String {
    levels.iter().map(usize::to_string).collect::<Vec<_>>().join(",")
}

impl fmt::Display for PoolingMethod {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PoolingMethod::Gem { p } => write!(f, "gem(p={p})"),
            PoolingMethod::Rmac { levels } => write!(f, "rmac(l={levels})"),
            PoolingMethod::NetVladSoft { alpha } => write!(f, "netvlad-soft(alpha={alpha})"),
            PoolingMethod::Mop { levels } => write!(f, "mop({})", join(levels)),
            PoolingMethod::Vlad { variant } => {
                let a = variant.args();
                if a.is_empty() {
                    f.write_str("vlad")
                } else {
                    write!(f, "vlad({})", a.join(","))
                }
            }
            PoolingMethod::Spvp { levels, weights, variant, soft } => {
                let mut a = vec![join(levels)];
                if *soft {
                    a.push("soft".into());
                }
                match weights {
                    LevelWeights::Patch => {}
                    LevelWeights::Equal => a.push("lw=equal".into()),
                    LevelWeights::Custom(w) => a.push(format!("lw={}", w.iter().map(|x| x.to_string()).collect::<Vec<_>>().join(":"))),
                }
                a.extend(variant.args());
                write!(f, "spvp({})", a.join(","))
            }
            other => f.write_str(other.name()),
        }
    }
}

impl FromStr for PoolingMethod {
    type Err = PoolError;

    fn from_str(s: &str) -> Result<Self> {
        let err = |reason: String| PoolError::Parse { input: s.to_string(), reason };
        let compact: String = s.chars().filter(|c| !c.is_whitespace()).collect::<String>().to_ascii_lowercase();
        let (name, args) = match compact.find('(') {
            Some(open) => {
                let inner = compact[open + 1..]
                    .strip_suffix(')')
                    .ok_or_else(|| err("missing closing ')'".into()))?;
                let args: Vec<&str> = if inner.is_empty() { Vec::new() } else { inner.split(',').collect() };
                (&compact[..open], Some(args))
            }
            None => (compact.as_str(), None),
        };
        let no_args = |m: PoolingMethod| match &args {
            Some(a) if !a.is_empty() => Err(err(format!("{} takes no parameters", m.name()))),
            _ => Ok(m),
        };
        // A single optional scalar, positional or `key=value` (any key in `keys`).
        let scalar = |keys: &[&str]| -> Result<Option<String>> {
            match args.as_deref() {
                None | Some([]) => Ok(None),
                Some([one]) => {
                    let value = match one.split_once('=') {
                        Some((k, v)) if keys.contains(&k) => v,
                        Some((k, _)) => return Err(err(format!("unknown parameter {k:?} (expected {})", keys[0]))),
                        None => one,
                    };
                    Ok(Some(value.to_string()))
                }
                Some(_) => Err(err("expected at most one parameter".into())),
            }
        };
        let positive_f32 = |v: &str| -> Result<f32> {
            match v.parse::<f32>() {
                Ok(x) if x.is_finite() && x > 0.0 => Ok(x),
                _ => Err(err(format!("{v:?} is not a positive number"))),
            }
        };
        let positive_usize = |v: &str| -> Result<usize> {
            match v.parse::<usize>() {
                Ok(x) if x > 0 => Ok(x),
                _ => Err(err(format!("{v:?} is not a positive integer"))),
            }
        };
        let level_list = || -> Result<Vec<usize>> {
            match args.as_deref() {
                None | Some([]) => Ok(DEFAULT_LEVELS.to_vec()),
                Some(items) => items.iter().map(|v| positive_usize(v)).collect(),
            }
        };
        match name {
            "mac" => no_args(PoolingMethod::Mac),
            "spoc" => no_args(PoolingMethod::Spoc),
            "bow" => no_args(PoolingMethod::Bow),
            "vlad" => {
                let mut variant = VladVariant::default();
                for a in args.iter().flatten() {
                    if !variant.apply(a).map_err(&err)? {
                        return Err(err(format!("unknown vlad option {a:?} (pow=A, rn, nointra)")));
                    }
                }
                Ok(PoolingMethod::Vlad { variant })
            }
            "gem" => Ok(PoolingMethod::Gem {
                p: scalar(&["p"])?.map(|v| positive_f32(&v)).transpose()?.unwrap_or(DEFAULT_GEM_P),
            }),
            "rmac" | "r-mac" => Ok(PoolingMethod::Rmac {
                levels: scalar(&["l", "levels"])?
                    .map(|v| positive_usize(&v))
                    .transpose()?
                    .unwrap_or(DEFAULT_RMAC_LEVELS),
            }),
            "netvlad-soft" | "netvlad_soft" | "netvladsoft" => Ok(PoolingMethod::NetVladSoft {
                alpha: scalar(&["alpha"])?
                    .map(|v| positive_f32(&v))
                    .transpose()?
                    .unwrap_or(DEFAULT_NETVLAD_ALPHA),
            }),
            "mop" => Ok(PoolingMethod::Mop { levels: level_list()? }),
            "spvp" => {
                let (mut levels, mut weights, mut variant, mut soft) = (Vec::new(), LevelWeights::Patch, VladVariant::default(), false);
                for a in args.iter().flatten() {
                    if *a == "soft" {
                        soft = true;
                    } else if let Some(w) = a.strip_prefix("lw=") {
                        weights = match w {
                            "patch" => LevelWeights::Patch,
                            "equal" => LevelWeights::Equal,
                            list => LevelWeights::Custom(
                                list.split(':').map(|x| positive_f32(x)).collect::<Result<Vec<f32>>>()?,
                            ),
                        };
                    } else if !variant.apply(a).map_err(&err)? {
                        levels.push(positive_usize(a)?);
                    }
                }
                if levels.is_empty() {
                    levels = DEFAULT_LEVELS.to_vec();
                }
                if let LevelWeights::Custom(w) = &weights {
                    if w.len() != levels.len() {
                        return Err(err(format!("lw= gives {} weights for {} levels", w.len(), levels.len())));
                    }
                }
                Ok(PoolingMethod::Spvp { levels, weights, variant, soft })
            }
            "" => Err(err("empty method name".into())),
            other => Err(err(format!(
                "unknown method {other:?} (expected mac, spoc, gem, rmac, bow, vlad, netvlad-soft, mop or spvp)"
            ))),
        }
    }
}
