//! Scoring one method's ranking on a dataset: the primary ground truth (the dataset's own list,
//! or the main distance D), the sweep over D, per-query outcomes for the figures, and position
//! errors. Everything a report prints comes from here.

use serde::Serialize;
use vpr_geo::EstimateConfig;

use crate::dataset::{Dataset, Positives};
use crate::evaluate::{evaluate, EvalConfig, ThresholdReport};
use crate::metrics::{MetricsConfig, Outcomes};
use crate::plot::outcome_map::class_of;
use crate::position_error::{is_geographic, position_errors, stats, ErrorStats};
use crate::truth::{ground_truth, TruthSource, TruthUsed};

/// How to score.
#[derive(Debug, Clone)]
pub struct ScoreConfig {
    /// Distance thresholds in metres (geographic datasets).
    pub thresholds: Vec<f64>,
    /// Tolerances in frame steps for the D sweep of frame-index datasets.
    pub frame_tolerances: Vec<f64>,
    pub truth: TruthSource,
    /// Recall and precision are reported for N = 1..=max_n.
    pub max_n: usize,
    pub estimate: EstimateConfig,
}

impl Default for ScoreConfig {
    fn default() -> Self {
        Self {
            thresholds: vec![10.0, 20.0, 25.0, 30.0, 40.0, 50.0],
            frame_tolerances: vec![0.0, 1.0, 2.0, 3.0, 5.0, 10.0],
            truth: TruthSource::Auto,
            max_n: 50,
            estimate: EstimateConfig::default(),
        }
    }
}

/// Metrics at one ground truth, in report form.
#[derive(Debug, Clone, Serialize)]
pub struct Entry {
    /// None for a dataset's threshold-free list.
    pub threshold: Option<f64>,
    /// "m" or "frames" (None with a threshold-free list).
    pub unit: Option<String>,
    /// "annotations" or "coordinates".
    pub truth: String,
    pub evaluated: usize,
    pub without_positives: usize,
    /// Recall@N for N = 1..=max_n (index N-1). NaN (null in JSON) when nothing was evaluated.
    pub recall: Vec<f64>,
    /// Precision@N for N = 1..=max_n.
    pub precision: Vec<f64>,
    pub outcomes: Outcomes,
}

impl Entry {
    pub fn recall_at(&self, n: usize) -> f64 {
        self.recall.get(n - 1).copied().unwrap_or(f64::NAN)
    }
    pub fn precision_at(&self, n: usize) -> f64 {
        self.precision.get(n - 1).copied().unwrap_or(f64::NAN)
    }
    /// Short form for figure titles: "gt list" or "D=25 m".
    pub fn short(&self) -> String {
        match self.threshold {
            None => "ground-truth list".into(),
            Some(d) => format!("D={d} {}", self.unit.as_deref().unwrap_or("")),
        }
    }

    /// "the dataset's list (annotations)" or "D=25 m (coordinates)".
    pub fn describe(&self) -> String {
        match self.threshold {
            None => format!("the dataset's list ({})", self.truth),
            Some(d) => format!("D={d} {} ({})", self.unit.as_deref().unwrap_or(""), self.truth),
        }
    }
}

/// Distances of the position errors, for geographic datasets.
#[derive(Debug, Clone, Serialize)]
pub struct PositionSummary {
    pub top1: Option<ErrorStats>,
    pub estimate: Option<ErrorStats>,
    /// Queries for which the estimator returned nothing.
    pub no_estimate: usize,
}

/// A method's scores.
#[derive(Debug, Clone, Serialize)]
pub struct Scores {
    pub main: Entry,
    /// Every ground truth evaluated (the main one included), ordered by D.
    pub sweep: Vec<Entry>,
    /// Median distance query -> top-1 (metres or frames), over `top1_error_count` queries.
    pub median_top1_error: Option<f64>,
    pub top1_error_count: usize,
    pub top1_error_unit: Option<String>,
    pub position: Option<PositionSummary>,
    /// Per query (subset order): rank of the first correct result at the main truth.
    #[serde(skip)]
    pub first_correct: Vec<Option<usize>>,
    /// Per query: outcome class (see `plot::outcome_map::CLASSES`).
    #[serde(skip)]
    pub classes: Vec<usize>,
    /// Per query: main-truth positives.
    #[serde(skip)]
    pub positives: Vec<Vec<usize>>,
}

fn entry(t: &ThresholdReport, unit: Option<&str>) -> Entry {
    let m = &t.metrics;
    Entry {
        threshold: t.threshold,
        unit: t.threshold.and(unit.map(str::to_string)),
        truth: match t.truth {
            TruthUsed::Annotations => "annotations".into(),
            TruthUsed::Coordinates => "coordinates".into(),
        },
        evaluated: m.evaluated,
        without_positives: m.without_positives,
        recall: m.recall.iter().map(|r| r.1).collect(),
        precision: m.precision.iter().map(|r| r.1).collect(),
        outcomes: m.outcomes,
    }
}

/// Every item has a position and all are frame indices.
pub fn is_frames(ds: &Dataset) -> bool {
    let all: Vec<_> = ds.db.iter().chain(&ds.queries).map(|i| i.position).collect();
    !all.is_empty() && all.iter().all(|p| matches!(p, Some(vpr_geo::Position::Frame(_))))
}

fn all_positioned(ds: &Dataset) -> bool {
    ds.db.iter().chain(&ds.queries).all(|i| i.position.is_some())
}

/// The step between consecutive database frames (median gap; 1 if unknown): Nordland's
/// thumbnails are every 10th frame, so one neighbour is 10 frames away.
pub fn frame_step(ds: &Dataset) -> f64 {
    let mut f: Vec<i64> =
        ds.db.iter().filter_map(|i| if let Some(vpr_geo::Position::Frame(x)) = i.position { Some(x) } else { None }).collect();
    f.sort_unstable();
    f.dedup();
    let gaps: Vec<f64> = f.windows(2).map(|w| (w[1] - w[0]) as f64).collect();
    crate::metrics::median(&gaps).unwrap_or(1.0).max(1.0)
}

/// The thresholds of the sweep, in the dataset's unit, and that unit.
pub fn sweep_thresholds(ds: &Dataset, cfg: &ScoreConfig) -> (Vec<f64>, &'static str) {
    if is_frames(ds) {
        let step = frame_step(ds);
        let mut ts: Vec<f64> = cfg.frame_tolerances.iter().map(|t| t * step).collect();
        // A sequence import's own tolerance is the main threshold, so it is always swept.
        if let Some(d) = ds.default_threshold.filter(|d| !ts.iter().any(|t| (t - d).abs() < 1e-9)) {
            ts.push(d);
        }
        ts.sort_by(f64::total_cmp);
        (ts, "frames")
    } else {
        (cfg.thresholds.clone(), "m")
    }
}

/// The main threshold when the dataset has no list of its own: its own default if swept, else
/// 25 (the usual VPR threshold) if swept, else the first.
pub fn main_threshold(ds: &Dataset, ts: &[f64]) -> Option<f64> {
    let has = |d: f64| ts.iter().any(|t| (t - d).abs() < 1e-9);
    ds.default_threshold.filter(|&d| has(d)).or(if has(25.0) { Some(25.0) } else { None }).or(ts.first().copied())
}

/// Score `ranking` (per query: (database index, score), best first) on `ds`.
pub fn score(ds: &Dataset, ranking: &[Vec<(usize, f32)>], cfg: &ScoreConfig) -> crate::Result<Scores> {
    let ids: Vec<Vec<usize>> = ranking.iter().map(|r| r.iter().map(|h| h.0).collect()).collect();
    let metrics = MetricsConfig { ns: (1..=cfg.max_n).collect(), curve_max: cfg.max_n };
    let fixed = matches!(ds.positives, Some(Positives::Fixed(_))) && cfg.truth != TruthSource::Coordinates;
    let (sweep_ts, unit) = sweep_thresholds(ds, cfg);
    let mut sweep = Vec::new();
    let mut main_d = None;
    let main;
    if fixed {
        let r = evaluate(ds, &ids, &EvalConfig { thresholds: vec![], truth: cfg.truth, metrics: metrics.clone() })?;
        main = entry(&r.per_threshold[0], None);
        sweep.push(main.clone());
        // The list has no D; a sweep needs every position.
        if all_positioned(ds) && !sweep_ts.is_empty() {
            let r = evaluate(
                ds,
                &ids,
                &EvalConfig { thresholds: sweep_ts.clone(), truth: TruthSource::Coordinates, metrics: metrics.clone() },
            )?;
            sweep.extend(r.per_threshold.iter().map(|t| entry(t, Some(unit))));
        }
    } else {
        let r = evaluate(ds, &ids, &EvalConfig { thresholds: sweep_ts.clone(), truth: cfg.truth, metrics: metrics.clone() })?;
        main_d = main_threshold(ds, &sweep_ts);
        sweep.extend(r.per_threshold.iter().map(|t| entry(t, Some(unit))));
        main = sweep
            .iter()
            .find(|e| e.threshold.zip(main_d).is_some_and(|(a, b)| (a - b).abs() < 1e-9))
            .cloned()
            .expect("main threshold is swept");
    }
    let (positives, _) = ground_truth(ds, main_d.unwrap_or(0.0), cfg.truth)?;
    let first_correct: Vec<Option<usize>> =
        ids.iter().zip(&positives).map(|(r, p)| r.iter().position(|i| p.contains(i)).map(|k| k + 1)).collect();
    let classes = first_correct.iter().zip(&positives).map(|(f, p)| class_of(*f, !p.is_empty())).collect();
    let errors = crate::evaluate::top1_errors(ds, &ids)?;
    let geo = is_geographic(ds);
    let position = if geo {
        let pe = position_errors(ds, ranking, &cfg.estimate)?;
        let est: Vec<f64> = pe.estimate.iter().flatten().copied().collect();
        let top1: Vec<f64> = pe.top1.iter().flatten().copied().collect();
        Some(PositionSummary {
            top1: stats(&top1),
            estimate: stats(&est),
            no_estimate: pe.estimates.iter().zip(&ds.queries).filter(|(e, q)| e.is_none() && q.position.is_some()).count(),
        })
    } else {
        None
    };
    Ok(Scores {
        main,
        sweep,
        median_top1_error: crate::metrics::median(&errors),
        top1_error_count: errors.len(),
        top1_error_unit: if errors.is_empty() { None } else { Some(if geo { "m" } else { "frames" }.into()) },
        position,
        first_correct,
        classes,
        positives,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Item;
    use vpr_geo::Position;

    #[test]
    fn fixed_list_with_frame_sweep() {
        let f = |i: i64| Position::Frame(i * 10);
        let ds = Dataset {
            name: "seq".into(),
            db: (0..5).map(|i| Item::new(format!("d{i}")).at(f(i))).collect(),
            queries: (0..3).map(|i| Item::new(format!("q{i}")).at(f(i))).collect(),
            positives: Some(Positives::Fixed(vec![vec![0], vec![1], vec![2]])),
            default_threshold: None,
        };
        let ranking = vec![vec![(0, 0.9), (1, 0.5)], vec![(0, 0.9), (1, 0.8)], vec![(4, 0.9), (3, 0.1)]];
        let cfg = ScoreConfig { frame_tolerances: vec![0.0, 1.0], max_n: 2, ..Default::default() };
        let s = score(&ds, &ranking, &cfg).unwrap();
        assert_eq!(s.main.threshold, None);
        assert_eq!(s.main.recall, vec![1.0 / 3.0, 2.0 / 3.0]);
        assert_eq!(s.main.precision, vec![1.0 / 3.0, 1.0 / 3.0]);
        assert_eq!(s.first_correct, vec![Some(1), Some(2), None]);
        assert_eq!(s.classes, vec![0, 1, 4]);
        // One frame step (10 frames) of tolerance: q1's top-1 (frame 0) and q2's rank 2 (frame 30) count.
        assert_eq!(s.sweep.len(), 3);
        assert_eq!(s.sweep[2].threshold, Some(10.0));
        assert_eq!(s.sweep[2].recall, vec![2.0 / 3.0, 1.0]);
        assert_eq!(s.median_top1_error, Some(10.0));
        assert!(s.position.is_none());
    }
}
