//! Nearest-neighbour search over global image descriptors for visual place recognition.
//!
//! A city's street images become one descriptor each; this crate indexes them and answers "which
//! database images are nearest to this query descriptor". It offers exact search ([`flat`]) and
//! compressed approximate search ([`pq`], [`ivf`]), named by FAISS-style factory strings
//! ([`factory`]), behind one [`Index`] type, and a crash-safe on-disk directory format ([`store`]).
//!
//! Scores follow FAISS conventions: inner product (higher is better) or squared L2 distance (lower
//! is better); missing results have id `-1`.

pub mod factory;
pub mod features;
pub mod flat;
pub mod index;
pub mod ivf;
pub mod pq;
mod quantizer;
pub mod segfile;
pub mod store;
pub mod topk;

pub use factory::IndexSpec;
pub use index::{Index, SearchParams};
pub use features::{FeaturesRef, StoredFeatures};
pub use store::{IndexReader, IndexWriter, LocalFeaturesMeta, ModelRecord};
pub use vpr_core::{Hit, ItemId, Place};

use serde::{Deserialize, Serialize};

/// How two descriptors are compared.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Metric {
    /// Inner product; for L2-normalised descriptors this is cosine similarity. Higher is better.
    InnerProduct,
    /// Squared Euclidean distance. Lower is better.
    L2,
}

impl Metric {
    /// Converts an internal "higher is better" score into the score reported to callers.
    ///
    /// Internally every search ranks by a similarity so one top-k routine serves both metrics;
    /// for L2 that similarity is the negated squared distance.
    #[inline]
    pub(crate) fn external(self, internal: f32) -> f32 {
        match self {
            Metric::InnerProduct => internal,
            Metric::L2 => -internal,
        }
    }

    /// The score reported for a missing result (FAISS reports -inf / +inf with id -1).
    pub(crate) fn missing(self) -> f32 {
        match self {
            Metric::InnerProduct => f32::NEG_INFINITY,
            Metric::L2 => f32::INFINITY,
        }
    }
}

impl std::fmt::Display for Metric {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Metric::InnerProduct => "ip",
            Metric::L2 => "l2",
        })
    }
}

impl std::str::FromStr for Metric {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "ip" | "inner_product" | "innerproduct" | "cosine" => Ok(Metric::InnerProduct),
            "l2" => Ok(Metric::L2),
            other => anyhow::bail!("unknown metric {other:?} (expected ip or l2)"),
        }
    }
}
