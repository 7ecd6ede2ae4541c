//! Scoring one method's ranking on a dataset: the primary ground truth (the dataset's own list,
//! or the main distance D), the sweep over D, per-query outcomes for the figures, and position
//! errors. Everything a report prints comes from here.

use serde::Serialize;
use vpr_geo::EstimateConfig;

use crate::metrics::{self, MetricsConfig, Outcomes};
use crate::position_error::{is_geographic, position_errors, stats, ErrorStats};
use crate::report::outcome_map::class_of;
use vpr_dataset::truth::{ground_truths_filtered, TruthFilter, TruthSource, TruthUsed};
use vpr_dataset::{Dataset, Positives};

/// How to score.
#[derive(Debug, Clone)]
pub struct ScoreConfig {
    /// Distance thresholds in metres (geographic datasets).
    pub thresholds: Vec<f64>,
    /// Tolerances in frame steps for the D sweep of frame-index datasets.
    pub frame_tolerances: Vec<f64>,
    pub truth: TruthSource,
    /// Positives must look within this many degrees of the query's heading (when both are
    /// known). None: headings are ignored, except on leave-one-out sets with headings, where
    /// [`DEFAULT_LOO_HEADING_TOLERANCE`] applies (a view of the same corner looking another way is
    /// another scene).
    pub heading_tolerance_deg: Option<f64>,
    /// Recall and precision are reported for N = 1..=max_n.
    pub max_n: usize,
    pub estimate: EstimateConfig,
}

/// Heading tolerance of leave-one-out sets when none is given: views 90 degrees apart differ.
pub const DEFAULT_LOO_HEADING_TOLERANCE: f64 = 45.0;

impl Default for ScoreConfig {
    fn default() -> Self {
        Self {
            thresholds: vec![10.0, 20.0, 25.0, 30.0, 40.0, 50.0],
            frame_tolerances: vec![0.0, 1.0, 2.0, 3.0, 5.0, 10.0],
            truth: TruthSource::Auto,
            heading_tolerance_deg: None,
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
    /// Calibration of the reported radius: the share of estimates whose true position lies
    /// within their own `radius_m` (a radius meant as ~2 sigma should hold ~90 %).
    pub truth_inside_radius: Option<f64>,
    /// Median reported radius (metres).
    pub median_radius_m: Option<f64>,
    /// Accuracy per confidence band: does the confidence rank the estimates?
    pub by_confidence: Vec<ConfidenceBand>,
}

/// Estimates whose confidence lies in `[low, high)`.
#[derive(Debug, Clone, Serialize)]
pub struct ConfidenceBand {
    pub low: f64,
    pub high: f64,
    pub count: usize,
    /// Share of them within 25 m of the truth.
    pub within_25m: f64,
    pub median_error_m: Option<f64>,
}

/// Confidence bands reported.
const BANDS: [(f64, f64); 4] = [(0.0, 0.3), (0.3, 0.6), (0.6, 0.9), (0.9, 1.01)];

fn calibration(pe: &crate::position_error::PositionErrors) -> (Option<f64>, Option<f64>, Vec<ConfidenceBand>) {
    let pairs: Vec<(&vpr_core::Estimate, f64)> =
        pe.estimates.iter().zip(&pe.estimate).filter_map(|(e, err)| Some((e.as_ref()?, (*err)?))).collect();
    if pairs.is_empty() {
        return (None, None, Vec::new());
    }
    let inside = pairs.iter().filter(|(e, err)| *err <= e.radius_m).count() as f64 / pairs.len() as f64;
    let radii: Vec<f64> = pairs.iter().map(|(e, _)| e.radius_m).collect();
    let bands = BANDS
        .iter()
        .map(|&(low, high)| {
            let errs: Vec<f64> = pairs.iter().filter(|(e, _)| e.confidence >= low && e.confidence < high).map(|(_, err)| *err).collect();
            ConfidenceBand {
                low,
                high: high.min(1.0),
                count: errs.len(),
                within_25m: errs.iter().filter(|&&e| e <= 25.0).count() as f64 / errs.len().max(1) as f64,
                median_error_m: crate::metrics::median(&errs),
            }
        })
        .collect();
    (Some(inside), crate::metrics::median(&radii), bands)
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

fn entry(list: &TruthList, m: &metrics::Metrics) -> Entry {
    Entry {
        threshold: list.threshold,
        unit: list.threshold.and(list.unit.map(str::to_string)),
        truth: match list.used {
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

/// One ground truth: the positives of every query at one threshold (or the dataset's list).
#[derive(Debug, Clone)]
pub struct TruthList {
    /// None for a dataset's threshold-free list.
    pub threshold: Option<f64>,
    pub unit: Option<&'static str>,
    pub used: TruthUsed,
    pub positives: Vec<Vec<usize>>,
}

/// Every ground truth a report uses, computed once per dataset and shared by all methods.
#[derive(Debug, Clone)]
pub struct Truth {
    /// The sweep, ordered by D (with a dataset's own list first when it has one).
    pub lists: Vec<TruthList>,
    /// Index of the main ground truth in `lists`.
    pub main: usize,
    /// Leave-one-out: per query, the database images a ranking must skip (its own panorama and
    /// those declared identical); None for other protocols.
    pub excluded: Option<Vec<Vec<usize>>>,
    /// The heading tolerance applied (degrees), if any.
    pub heading_tolerance_deg: Option<f64>,
}

impl Truth {
    pub fn new(ds: &Dataset, cfg: &ScoreConfig) -> crate::Result<Truth> {
        let has_headings = ds.db.iter().chain(&ds.queries).any(|i| i.heading_deg.is_some());
        let tol = cfg.heading_tolerance_deg.or((ds.leave_one_out && has_headings).then_some(DEFAULT_LOO_HEADING_TOLERANCE));
        let filter = TruthFilter { heading_tolerance_deg: tol };
        let fixed = matches!(ds.positives, Some(Positives::Fixed(_))) && cfg.truth != TruthSource::Coordinates;
        let (sweep_ts, unit) = sweep_thresholds(ds, cfg);
        let mut lists = Vec::new();
        let main;
        if fixed {
            let (p, used) = ground_truths_filtered(ds, &[0.0], cfg.truth, &filter)?.pop().expect("one list");
            lists.push(TruthList { threshold: None, unit: None, used, positives: p });
            main = 0;
            // The list has no D; a sweep needs every position.
            if all_positioned(ds) && !sweep_ts.is_empty() {
                for (&d, (p, used)) in sweep_ts.iter().zip(ground_truths_filtered(ds, &sweep_ts, TruthSource::Coordinates, &filter)?) {
                    lists.push(TruthList { threshold: Some(d), unit: Some(unit), used, positives: p });
                }
            }
        } else {
            if sweep_ts.is_empty() {
                return Err(crate::EvalError::Invalid("no distance thresholds configured".into()));
            }
            for (&d, (p, used)) in sweep_ts.iter().zip(ground_truths_filtered(ds, &sweep_ts, cfg.truth, &filter)?) {
                lists.push(TruthList { threshold: Some(d), unit: Some(unit), used, positives: p });
            }
            let main_d = main_threshold(ds, &sweep_ts).expect("sweep is not empty");
            main = lists.iter().position(|l| l.threshold.is_some_and(|t| (t - main_d).abs() < 1e-9)).expect("main threshold is swept");
        }
        let excluded = ds.leave_one_out.then(|| vpr_dataset::protocol::exclusions(ds));
        Ok(Truth { lists, main, excluded, heading_tolerance_deg: tol })
    }

    /// The main ground truth's positives.
    pub fn positives(&self) -> &[Vec<usize>] {
        &self.lists[self.main].positives
    }

    /// The largest number of database images any query must skip (0 without exclusions): a
    /// ranking asked for N results keeps N after dropping them if it first retrieves N + this.
    pub fn max_excluded(&self) -> usize {
        self.excluded.as_ref().map_or(0, |e| e.iter().map(Vec::len).max().unwrap_or(0))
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

/// Score `ranking` (per query: (database index, score), best first) on `ds` against the ground
/// truths of `truth` ([`Truth::new`] of the same dataset and config).
pub fn score(ds: &Dataset, truth: &Truth, ranking: &[Vec<(usize, f32)>], cfg: &ScoreConfig) -> crate::Result<Scores> {
    let ids: Vec<Vec<usize>> = ranking.iter().map(|r| r.iter().map(|h| h.0).collect()).collect();
    metrics::validate_rankings(&ids, ds.queries.len(), ds.db.len())?;
    if let Some(ex) = &truth.excluded {
        for (q, r) in ids.iter().enumerate() {
            if let Some(&bad) = r.iter().find(|i| ex[q].binary_search(i).is_ok()) {
                return Err(crate::EvalError::Invalid(format!("query {q}'s ranking holds database image {bad}, which leave-one-out excludes")));
            }
        }
    }
    let mcfg = MetricsConfig { ns: (1..=cfg.max_n).collect(), curve_max: cfg.max_n };
    let sweep: Vec<Entry> = truth
        .lists
        .iter()
        .map(|l| Ok(entry(l, &metrics::compute(&ids, &l.positives, ds.db.len(), &mcfg)?)))
        .collect::<crate::Result<_>>()?;
    let main = sweep[truth.main].clone();
    let positives = truth.positives().to_vec();
    let first_correct: Vec<Option<usize>> =
        ids.iter().zip(&positives).map(|(r, p)| r.iter().position(|i| p.contains(i)).map(|k| k + 1)).collect();
    let classes = first_correct.iter().zip(&positives).map(|(f, p)| class_of(*f, !p.is_empty())).collect();
    let errors = crate::evaluate::top1_errors(ds, &ids)?;
    let geo = is_geographic(ds);
    let position = if geo {
        let pe = position_errors(ds, ranking, &cfg.estimate)?;
        let est: Vec<f64> = pe.estimate.iter().flatten().copied().collect();
        let top1: Vec<f64> = pe.top1.iter().flatten().copied().collect();
        let (truth_inside_radius, median_radius_m, by_confidence) = calibration(&pe);
        Some(PositionSummary {
            top1: stats(&top1),
            estimate: stats(&est),
            no_estimate: pe.estimates.iter().zip(&ds.queries).filter(|(e, q)| e.is_none() && q.position.is_some()).count(),
            truth_inside_radius,
            median_radius_m,
            by_confidence,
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
    use vpr_dataset::Item;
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
            leave_one_out: false,
        };
        let ranking = vec![vec![(0, 0.9), (1, 0.5)], vec![(0, 0.9), (1, 0.8)], vec![(4, 0.9), (3, 0.1)]];
        let cfg = ScoreConfig { frame_tolerances: vec![0.0, 1.0], max_n: 2, ..Default::default() };
        let s = score(&ds, &Truth::new(&ds, &cfg).unwrap(), &ranking, &cfg).unwrap();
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
