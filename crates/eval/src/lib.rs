//! Evaluation of visual place recognition on a dataset (`vpr_dataset`): the metrics papers report
//! (Recall@N, Precision@N, outcome breakdown, median top-1 error, position error), and what
//! `vpr eval` builds on them: a local-feature cache, running pooling pipelines side by side, and
//! the report folder with its figures.
//!
//! Typical use: `let ds = vpr_dataset::import(dir, None)?;` then
//! `evaluate::evaluate(&ds, &rankings, &EvalConfig::default())?`.

pub mod error;
pub mod evaluate;
pub mod methods;
pub mod metrics;
pub mod position_error;
pub mod report;
pub mod rerank;

pub use error::{EvalError, Result};
pub use evaluate::{evaluate, EvalConfig, Report, ThresholdReport};
pub use metrics::{Metrics, MetricsConfig, Outcomes};
pub use vpr_dataset::{Dataset, Item, TruthSource};
