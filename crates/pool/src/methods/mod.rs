//! Global descriptors pooled from a set of local features.
//!
//! One module per family: [`global`] (MAC, SPoC, GeM), [`rmac`](mod@rmac) (R-MAC on
//! the dense map), [`bow`](mod@bow) (TF-IDF bag of words), [`vlad`](mod@vlad) (VLAD and the
//! soft-assignment NetVLAD aggregation), [`pyramid`] (SPVP and MOP) and
//! [`spec`] (the string-named [`PoolingMethod`] dispatching to all of them).
//! Unless a function says otherwise its output is L2-normalised.

pub mod bow;
pub mod global;
pub mod pyramid;
pub mod rmac;
pub mod spec;
pub mod vlad;

pub use bow::{bow, word_histogram, Idf};
pub use global::{gem, mac, spoc, GemInput, GEM_EPS};
pub use pyramid::{mop, patch_index, patch_vlads, spvp, LevelWeights, MopAggregate, MopConfig, PyramidLayout, SpvpConfig, SpvpPca, SpvpProjection, DEFAULT_LEVELS};
pub use rmac::{rmac, rmac_features, rmac_regions, Region, DEFAULT_RMAC_LEVELS};
pub use spec::{PoolInput, PoolingMethod, VladVariant, DEFAULT_GEM_P};
pub use vlad::{netvlad_alpha, netvlad_soft, normalize_vlad, vlad, VladNorm, DEFAULT_NETVLAD_ALPHA};
