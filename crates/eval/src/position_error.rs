//! How far off the answer is, in metres: the top-1 result's position and the position estimated
//! from the top-K ([`vpr_geo::estimate_position`]), each against the query's true position.
//! Only geographic datasets have metres; frame-index datasets are skipped by the caller.

use serde::Serialize;
use vpr_geo::{estimate_position, Candidate, Estimate, EstimateConfig, Position};

use vpr_dataset::Dataset;
use crate::error::Result;

/// Summary of a distribution of errors (metres).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ErrorStats {
    pub count: usize,
    pub median_m: f64,
    pub p90_m: f64,
    pub mean_m: f64,
    pub within_10m: f64,
    pub within_25m: f64,
    pub within_50m: f64,
}

/// Statistics of finite errors; `None` when there are none. Percentiles are nearest-rank.
pub fn stats(errors: &[f64]) -> Option<ErrorStats> {
    let mut v: Vec<f64> = errors.iter().copied().filter(|e| e.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let pct = |p: f64| v[((p * n as f64).ceil() as usize).clamp(1, n) - 1];
    let share = |d: f64| v.iter().filter(|&&e| e <= d).count() as f64 / n as f64;
    Some(ErrorStats {
        count: n,
        median_m: crate::metrics::median(&v).expect("non-empty"),
        p90_m: pct(0.9),
        mean_m: v.iter().sum::<f64>() / n as f64,
        within_10m: share(10.0),
        within_25m: share(25.0),
        within_50m: share(50.0),
    })
}

/// Whether every query and database position is geographic (metres make sense).
pub fn is_geographic(ds: &Dataset) -> bool {
    let any = ds.queries.iter().chain(&ds.db).any(|i| i.position.is_some());
    any && ds.queries.iter().chain(&ds.db).filter_map(|i| i.position).all(|p| p.is_geographic())
}

/// Per query: the top-1 error and the estimate with its error (None where the query or its
/// candidates have no position).
pub struct PositionErrors {
    pub top1: Vec<Option<f64>>,
    pub estimates: Vec<Option<Estimate>>,
    pub estimate: Vec<Option<f64>>,
}

fn latlon(p: &Option<Position>) -> Option<(f64, f64)> {
    p.as_ref().and_then(|p| p.to_latlon().ok())
}

/// Errors of top-1 and of the estimate from each query's ranked (database index, score) list.
pub fn position_errors(ds: &Dataset, ranking: &[Vec<(usize, f32)>], cfg: &EstimateConfig) -> Result<PositionErrors> {
    let mut out = PositionErrors { top1: Vec::new(), estimates: Vec::new(), estimate: Vec::new() };
    for (q, r) in ds.queries.iter().zip(ranking) {
        let Some((qlat, qlon)) = latlon(&q.position) else {
            out.top1.push(None);
            out.estimates.push(None);
            out.estimate.push(None);
            continue;
        };
        let top1 = r.first().and_then(|&(d, _)| latlon(&ds.db[d].position)).map(|(a, b)| vpr_geo::haversine(qlat, qlon, a, b));
        let cands: Vec<Candidate> = r
            .iter()
            .filter_map(|&(d, score)| {
                let (lat, lon) = latlon(&ds.db[d].position)?;
                Some(Candidate { lat, lon, score, heading_deg: ds.db[d].heading_deg.map(f64::from) })
            })
            .collect();
        let est = estimate_position(&cands, cfg);
        out.estimate.push(est.as_ref().map(|e| vpr_geo::estimate::error_m(e, qlat, qlon)));
        out.estimates.push(est);
        out.top1.push(top1);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_by_hand() {
        let s = stats(&[1.0, 30.0, 5.0, 100.0, f64::NAN]).unwrap();
        assert_eq!(s.count, 4);
        assert_eq!(s.median_m, 17.5);
        assert_eq!(s.p90_m, 100.0);
        assert_eq!((s.within_10m, s.within_25m, s.within_50m), (0.5, 0.5, 0.75));
        assert!(stats(&[]).is_none());
    }
}
