//! One call from (dataset, rankings) to a report over several distance thresholds.

use std::fmt;

use vpr_dataset::{Dataset, Positives};
use crate::error::{EvalError, Result};
use crate::metrics::{self, Metrics, MetricsConfig};
use vpr_dataset::truth::{ground_truth, ground_truths, TruthSource, TruthUsed};

/// What to evaluate.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalConfig {
    /// Distance thresholds D (metres; frames for sequence datasets).
    pub thresholds: Vec<f64>,
    pub truth: TruthSource,
    pub metrics: MetricsConfig,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            thresholds: vec![10.0, 20.0, 25.0, 30.0, 40.0, 50.0],
            truth: TruthSource::Auto,
            metrics: MetricsConfig::default(),
        }
    }
}

/// Metrics at one threshold. `threshold` is `None` for a dataset's threshold-free list.
#[derive(Debug, Clone, PartialEq)]
pub struct ThresholdReport {
    pub threshold: Option<f64>,
    pub truth: TruthUsed,
    pub metrics: Metrics,
}

/// The full evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub dataset: String,
    pub queries: usize,
    pub per_threshold: Vec<ThresholdReport>,
    /// Median distance between each query and its top-1 result (metres, or frames), over the
    /// queries where both have a position; independent of the threshold.
    pub median_top1_error: Option<f64>,
    /// How many queries entered that median.
    pub top1_error_count: usize,
}

/// Evaluate `rankings` (one per query, database indices best first) on `ds`.
pub fn evaluate(ds: &Dataset, rankings: &[Vec<usize>], cfg: &EvalConfig) -> Result<Report> {
    metrics::validate_rankings(rankings, ds.queries.len(), ds.db.len())?;
    let mut per_threshold = Vec::new();
    let fixed = matches!(ds.positives, Some(Positives::Fixed(_))) && cfg.truth != TruthSource::Coordinates;
    if fixed {
        let (gt, truth) = ground_truth(ds, 0.0, cfg.truth)?;
        let metrics = metrics::compute(rankings, &gt, ds.db.len(), &cfg.metrics)?;
        per_threshold.push(ThresholdReport { threshold: None, truth, metrics });
    } else {
        if cfg.thresholds.is_empty() {
            return Err(EvalError::Invalid("no distance thresholds configured".into()));
        }
        for (&d, (gt, truth)) in cfg.thresholds.iter().zip(ground_truths(ds, &cfg.thresholds, cfg.truth)?) {
            let metrics = metrics::compute(rankings, &gt, ds.db.len(), &cfg.metrics)?;
            per_threshold.push(ThresholdReport { threshold: Some(d), truth, metrics });
        }
    }
    let errors = top1_errors(ds, rankings)?;
    Ok(Report {
        dataset: ds.name.clone(),
        queries: ds.queries.len(),
        per_threshold,
        median_top1_error: metrics::median(&errors),
        top1_error_count: errors.len(),
    })
}

/// Distance from each query to its top-1 result, for queries where both have a position.
pub fn top1_errors(ds: &Dataset, rankings: &[Vec<usize>]) -> Result<Vec<f64>> {
    let mut out = Vec::new();
    for (q, r) in ds.queries.iter().zip(rankings) {
        let (Some(qp), Some(&top)) = (q.position, r.first()) else { continue };
        if let Some(dp) = ds.db.get(top).and_then(|d| d.position) {
            out.push(qp.distance(&dp)?);
        }
    }
    Ok(out)
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{}: {} queries", self.dataset, self.queries)?;
        for t in &self.per_threshold {
            let d = t.threshold.map_or("fixed".to_string(), |d| format!("D={d}"));
            let m = &t.metrics;
            let rec: Vec<String> = m.recall.iter().map(|(n, r)| format!("R@{n}={:.4}", r)).collect();
            let pre: Vec<String> = m.precision.iter().map(|(n, p)| format!("P@{n}={:.4}", p)).collect();
            let o = m.outcomes;
            writeln!(
                f,
                "  {d:>8} ({:?}): {} evaluated, {} without positives | {} | {} | first correct: 1:{} 2-5:{} 6-10:{} 11-20:{} >20:{}",
                t.truth,
                m.evaluated,
                m.without_positives,
                rec.join(" "),
                pre.join(" "),
                o.rank1,
                o.rank2_5,
                o.rank6_10,
                o.rank11_20,
                o.not_within_20
            )?;
        }
        match self.median_top1_error {
            Some(e) => write!(f, "  median top-1 position error {e:.2} over {} queries", self.top1_error_count),
            None => write!(f, "  median top-1 position error: n/a (no positions)"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use vpr_dataset::{Item, ThresholdPositives};
    use vpr_geo::Position;

    /// Three database points on a line 0, 15, 35 m east of the query origin (UTM, one zone).
    fn toy() -> Dataset {
        let at = |e: f64| Position::Utm { east: 500_000.0 + e, north: 4_000_000.0, zone: 17, north_hemisphere: true };
        Dataset {
            name: "line".into(),
            db: vec![Item::new("d0").at(at(0.0)), Item::new("d1").at(at(15.0)), Item::new("d2").at(at(35.0))],
            queries: vec![Item::new("q0").at(at(30.0)), Item::new("q1").at(at(-100.0))],
            positives: None,
            default_threshold: None,
            leave_one_out: false,
        }
    }

    #[test]
    fn coordinates_at_several_thresholds() {
        let ds = toy();
        let rankings = vec![vec![1, 2, 0], vec![0, 1, 2]];
        let cfg = EvalConfig { thresholds: vec![10.0, 20.0, 40.0], ..Default::default() };
        let r = evaluate(&ds, &rankings, &cfg).unwrap();
        // D=10: q0 positives {d2}, found at rank 2; q1 has none (excluded).
        let m10 = &r.per_threshold[0].metrics;
        assert_eq!((m10.evaluated, m10.without_positives), (1, 1));
        assert_eq!((m10.recall_at(1), m10.recall_at(5)), (Some(0.0), Some(1.0)));
        // D=20: q0 positives {d1, d2}: rank 1 correct, P@5 = 2/5.
        let m20 = &r.per_threshold[1].metrics;
        assert_eq!((m20.recall_at(1), m20.precision_at(5)), (Some(1.0), Some(0.4)));
        // D=40: q0 all three.
        assert_eq!(r.per_threshold[2].metrics.precision_at(1), Some(1.0));
        // Top-1 errors: q0 -> d1 is 15 m, q1 -> d0 is 100 m; median 57.5.
        assert_eq!(r.median_top1_error, Some(57.5));
        assert!(r.to_string().contains("R@1=1.0000"));
    }

    #[test]
    fn annotations_and_fixed_lists() {
        let mut ds = toy();
        ds.positives = Some(Positives::PerThreshold(vec![ThresholdPositives {
            threshold: 20.0,
            positives: vec![vec![0], vec![0]],
        }]));
        let rankings = vec![vec![0, 1], vec![1, 0]];
        let cfg = EvalConfig { thresholds: vec![20.0], truth: TruthSource::Annotations, ..Default::default() };
        let r = evaluate(&ds, &rankings, &cfg).unwrap();
        assert_eq!(r.per_threshold[0].truth, TruthUsed::Annotations);
        assert_eq!(r.per_threshold[0].metrics.recall_at(1), Some(0.5));
        // Auto falls back to coordinates where no annotation exists.
        let cfg = EvalConfig { thresholds: vec![20.0, 40.0], ..Default::default() };
        let r = evaluate(&ds, &rankings, &cfg).unwrap();
        assert_eq!(r.per_threshold[1].truth, TruthUsed::Coordinates);
        let cfg = EvalConfig { thresholds: vec![40.0], truth: TruthSource::Annotations, ..Default::default() };
        assert!(evaluate(&ds, &rankings, &cfg).is_err());
        // Threshold-free lists give one row.
        ds.positives = Some(Positives::Fixed(vec![vec![1], vec![2]]));
        let r = evaluate(&ds, &rankings, &EvalConfig::default()).unwrap();
        assert_eq!(r.per_threshold.len(), 1);
        assert_eq!(r.per_threshold[0].threshold, None);
        assert_eq!(r.per_threshold[0].metrics.recall_at(5), Some(0.5));
        assert!(evaluate(&ds, &rankings[..1], &EvalConfig::default()).is_err());
    }
}
