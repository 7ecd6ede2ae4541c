//! The report folder of `vpr eval`: what was run on which inputs, every number (report.json,
//! report.csv), the tables (report.md), per-method predictions and arrays, and the figures.

pub mod figures;
pub mod files;
pub mod grid;
pub mod outcome_map;
pub mod resume;
pub mod score;
pub mod tables;

use serde::Serialize;

use vpr_dataset::subset::Excluded;
pub use score::{score, Entry, ScoreConfig, Scores, Truth, TruthList};

/// How queries were counted — printed in report.md and stored in report.json, so a number is
/// never read without its denominator.
pub const COUNTING: [&str; 4] = [
    "Recall@N = (queries with at least one correct database image among their first N results) / (evaluated queries).",
    "Evaluated queries are those with at least one positive at the ground truth used. A query without any positive cannot be answered correctly; it is excluded from every denominator and counted as `without_positives`.",
    "A query whose image is missing or unreadable, or that has no position where the ground truth is computed from positions, is excluded before evaluation and counted under `excluded_queries` by reason.",
    "A database image that is missing, unreadable or without a needed position is removed from the database; queries whose only positives were such images become queries without positives (counted as above).",
];

/// The Precision@N definition used (the SPVP paper's printed formula has a typo).
pub const PRECISION_DEFINITION: &str = "Precision@N = mean over evaluated queries of (number of correct images among the first N results) / N; a ranking shorter than N counts the missing entries as wrong. The SPVP paper prints this formula labelled `Recall@N` and without the division by N (which would be a mean count, not a precision); its text (\"percentage of correct images in the retrieved result\") fixes the /N.";

/// The inputs and what was left out.
#[derive(Debug, Clone, Serialize)]
pub struct InputSummary {
    pub db_listed: usize,
    pub queries_listed: usize,
    pub db_used: usize,
    pub queries_used: usize,
    pub excluded_db: Vec<Excluded>,
    pub excluded_queries: Vec<Excluded>,
    /// Counts by reason, e.g. {"missing": 1}.
    pub excluded_db_counts: std::collections::BTreeMap<String, usize>,
    pub excluded_query_counts: std::collections::BTreeMap<String, usize>,
}

/// Local feature extraction of one backbone.
#[derive(Debug, Clone, Serialize)]
pub struct ExtractionSummary {
    pub backbone: String,
    pub mode: String,
    /// Features kept per image (None: all).
    pub top_k: Option<usize>,
    pub max_side: u32,
    pub upscale_to: Option<u32>,
    pub images: usize,
    /// Images that went through the network in this run.
    pub extracted: usize,
    pub from_cache: usize,
    pub failed: usize,
    /// Whether the network was loaded at all.
    pub backbone_loaded: bool,
    pub seconds: f64,
    pub mean_features_per_image: f64,
}

/// One backbone x pipeline.
#[derive(Debug, Clone, Serialize)]
pub struct MethodReport {
    pub backbone: String,
    /// Canonical pipeline string (what `vpr train --pipeline` accepts).
    pub pipeline: String,
    /// Short name for tables and legends.
    pub label: String,
    /// Folder (relative to the report) with this method's files.
    pub dir: String,
    pub descriptor_dim: usize,
    pub train_seconds: f64,
    pub describe_seconds: f64,
    pub search_seconds: f64,
    /// Training notes (e.g. a PCA kept fewer components than asked).
    pub notes: Vec<String>,
    pub scores: Scores,
}

/// A method that could not be run, and why.
#[derive(Debug, Clone, Serialize)]
pub struct FailedMethod {
    pub backbone: String,
    pub pipeline: String,
    pub error: String,
}

/// Everything in report.json.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub tool: String,
    pub dataset: String,
    pub dataset_path: String,
    pub format: String,
    pub seed: u64,
    /// "m" or "frames": the unit of D and of the top-1 error.
    pub unit: String,
    /// The main ground truth, in words.
    pub main_truth: String,
    pub sweep_thresholds: Vec<f64>,
    pub input: InputSummary,
    pub counting: Vec<String>,
    pub precision_definition: String,
    pub extraction: Vec<ExtractionSummary>,
    pub methods: Vec<MethodReport>,
    pub failed_methods: Vec<FailedMethod>,
    pub notes: Vec<String>,
    pub figures: Vec<String>,
}

/// A file-name-safe version of a label.
pub fn slug(s: &str) -> String {
    let mut out = String::new();
    for c in s.chars() {
        if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
            out.push(c);
        } else if !out.ends_with('_') {
            out.push('_');
        }
    }
    out.trim_matches('_').to_string()
}

/// Write report.json (atomically).
pub fn write_json(dir: &std::path::Path, r: &RunReport) -> std::io::Result<()> {
    let bytes = serde_json::to_vec_pretty(r).map_err(std::io::Error::other)?;
    vpr_data::write_atomic(&dir.join("report.json"), &bytes)
}
