//! Evaluation of visual place recognition: datasets (database and query images with
//! positions), ground truth ("correct" = within D metres, or the authors' own lists), and the
//! metrics papers report (Recall@N, Precision@N, outcome breakdown, median top-1 error); and
//! what `vpr eval` builds on them: a local-feature cache, running pooling pipelines side by side,
//! position errors, and the report folder with its figures.
//!
//! Typical use: `let ds = import::import(dir, None)?;` then
//! `evaluate::evaluate(&ds, &rankings, &EvalConfig::default())?`.

pub mod cache;
pub mod dataset;
pub mod error;
pub mod evaluate;
pub mod import;
pub mod methods;
pub mod metrics;
pub mod npy_object;
pub mod plot;
pub mod position_error;
pub mod report;
pub mod subset;
pub mod truth;

pub use dataset::{Dataset, Item, Positives, ThresholdPositives};
pub use error::{EvalError, Result};
pub use evaluate::{evaluate, EvalConfig, Report, ThresholdReport};
pub use import::{detect, import, Format, PatchNetVladOptions};
pub use metrics::{Metrics, MetricsConfig, Outcomes};
pub use truth::{
    agreement, from_positions, from_positions_multi, ground_truth, ground_truths, Agreement, TruthSource, TruthUsed,
};
pub use vpr_geo::Position;
