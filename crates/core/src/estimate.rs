//! Where the query was taken: the answer of the online stage.

use serde::{Deserialize, Serialize};

/// The estimated position of a query (made by `vpr_geo::estimate_position` from its matches).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub lat: f64,
    pub lon: f64,
    /// Credible radius (metres): the circle around the estimate that holds the configured share
    /// (default 90 %) of the matches' weight, so the truth lies inside about that often.
    pub radius_m: f64,
    /// Share of the total score weight that the supporting matches hold, in (0, 1].
    pub confidence: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_deg: Option<f64>,
    /// Number of matches that agree on the estimate.
    pub support: usize,
    /// Indices (into the candidates given) of the supporting matches, best score first.
    #[serde(default)]
    pub members: Vec<usize>,
}
