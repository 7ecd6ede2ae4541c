//! Retrieval metrics over rankings (database indices per query, best first).
//!
//! Conventions, fixed here so that every caller reports the same numbers:
//! * A query **with no positive** at the threshold cannot be answered correctly by any ranking.
//!   It is *excluded* from every denominator and reported in [`Metrics::without_positives`]
//!   (NetVLAD / Patch-NetVLAD count them the same way).
//! * **Recall@N** = (queries with at least one positive among their first N results) /
//!   (queries with a positive). This is the OR-over-ranks formula of the SPVP paper.
//! * **Precision@N** = mean over queries with a positive of (number of positives among the
//!   first N results) / N. A ranking shorter than N counts its missing entries as wrong.
//!   The SPVP paper (`shared/paper/spvp-paper.tex`, the equation after "the Precision@N is
//!   calculated as") prints this formula with two typos: it is labelled `Recall@N`, and it
//!   lacks the division by N, so as printed it would be the mean *count* of correct images,
//!   up to N, not a precision; the text ("percentage of correct images in the retrieved
//!   result") confirms the /N.
//! * The **outcome breakdown** puts each query with a positive into one bucket by the rank of
//!   its first correct result: 1, 2-5, 6-10, 11-20, or not within 20.

use crate::error::{EvalError, Result};

/// Which cut-offs to report.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricsConfig {
    /// N for Recall@N and Precision@N.
    pub ns: Vec<usize>,
    /// The recall curve covers N = 1..=curve_max.
    pub curve_max: usize,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self { ns: vec![1, 5, 10, 20], curve_max: 50 }
    }
}

/// Queries grouped by the rank of their first correct result.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Outcomes {
    pub rank1: usize,
    pub rank2_5: usize,
    pub rank6_10: usize,
    pub rank11_20: usize,
    pub not_within_20: usize,
}

/// Metrics at one ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct Metrics {
    /// Queries with at least one positive: the denominator of every rate.
    pub evaluated: usize,
    /// Queries with no positive, excluded from the rates.
    pub without_positives: usize,
    /// `(N, Recall@N)` for each configured N. NaN when `evaluated == 0`.
    pub recall: Vec<(usize, f64)>,
    /// `(N, Precision@N)` for each configured N. NaN when `evaluated == 0`.
    pub precision: Vec<(usize, f64)>,
    /// `recall_curve[n - 1]` = Recall@n for n = 1..=curve_max.
    pub recall_curve: Vec<f64>,
    pub outcomes: Outcomes,
}

impl Metrics {
    /// Recall@N if N was configured.
    pub fn recall_at(&self, n: usize) -> Option<f64> {
        self.recall.iter().find(|r| r.0 == n).map(|r| r.1)
    }
    /// Precision@N if N was configured.
    pub fn precision_at(&self, n: usize) -> Option<f64> {
        self.precision.iter().find(|r| r.0 == n).map(|r| r.1)
    }
}

/// Reject rankings that would make the metrics meaningless: wrong query count, indices outside
/// the database, or an index repeated within one ranking (which would inflate precision).
pub fn validate_rankings(rankings: &[Vec<usize>], queries: usize, db_len: usize) -> Result<()> {
    if rankings.len() != queries {
        return Err(EvalError::Invalid(format!("{} rankings for {queries} queries", rankings.len())));
    }
    for (q, r) in rankings.iter().enumerate() {
        if let Some(&bad) = r.iter().find(|&&i| i >= db_len) {
            return Err(EvalError::Invalid(format!(
                "ranking of query {q} contains {bad}, database has {db_len} images"
            )));
        }
        let mut s = r.clone();
        s.sort_unstable();
        if let Some(w) = s.windows(2).find(|w| w[0] == w[1]) {
            return Err(EvalError::Invalid(format!("ranking of query {q} repeats database index {}", w[0])));
        }
    }
    Ok(())
}

/// Compute all metrics; `positives[q]` lists the correct database indices of query q (any order).
pub fn compute(
    rankings: &[Vec<usize>],
    positives: &[Vec<usize>],
    db_len: usize,
    cfg: &MetricsConfig,
) -> Result<Metrics> {
    validate_rankings(rankings, positives.len(), db_len)?;
    if cfg.ns.contains(&0) {
        return Err(EvalError::Invalid("N = 0 is not a cut-off".into()));
    }
    let curve_max = cfg.curve_max;
    let mut first_hits = vec![0usize; curve_max.max(20) + 1]; // first_hits[r] = queries first correct at rank r
    let mut precision_sum = vec![0.0f64; cfg.ns.len()];
    let (mut evaluated, mut without) = (0usize, 0usize);
    let mut outcomes = Outcomes::default();
    for (ranking, pos) in rankings.iter().zip(positives) {
        if pos.is_empty() {
            without += 1;
            continue;
        }
        evaluated += 1;
        let mut pos = pos.clone();
        pos.sort_unstable();
        let hit = |i: &usize| pos.binary_search(i).is_ok();
        let first = ranking.iter().position(hit).map(|r| r + 1);
        match first {
            Some(1) => outcomes.rank1 += 1,
            Some(2..=5) => outcomes.rank2_5 += 1,
            Some(6..=10) => outcomes.rank6_10 += 1,
            Some(11..=20) => outcomes.rank11_20 += 1,
            _ => outcomes.not_within_20 += 1,
        }
        if let Some(r) = first.filter(|&r| r < first_hits.len()) {
            first_hits[r] += 1;
        }
        for (k, &n) in cfg.ns.iter().enumerate() {
            let correct = ranking.iter().take(n).filter(|i| hit(i)).count();
            precision_sum[k] += correct as f64 / n as f64;
        }
        // Recall at configured N beyond the curve is computed directly below.
    }
    let denom = evaluated as f64;
    let rate = |x: usize| if evaluated == 0 { f64::NAN } else { x as f64 / denom };
    let mut cum = 0usize;
    let mut cumulative = Vec::with_capacity(first_hits.len());
    for &h in &first_hits {
        cum += h;
        cumulative.push(cum);
    }
    let recall_curve = (1..=curve_max).map(|n| rate(cumulative[n])).collect();
    let recall = cfg
        .ns
        .iter()
        .map(|&n| {
            let c = if n < cumulative.len() { cumulative[n] } else { count_within(rankings, positives, n) };
            (n, rate(c))
        })
        .collect();
    let precision = cfg
        .ns
        .iter()
        .zip(&precision_sum)
        .map(|(&n, &s)| (n, if evaluated == 0 { f64::NAN } else { s / denom }))
        .collect();
    Ok(Metrics { evaluated, without_positives: without, recall, precision, recall_curve, outcomes })
}

/// Queries (with a positive) that have one within their first `n` results.
fn count_within(rankings: &[Vec<usize>], positives: &[Vec<usize>], n: usize) -> usize {
    rankings.iter().zip(positives).filter(|(r, p)| !p.is_empty() && r.iter().take(n).any(|i| p.contains(i))).count()
}

pub use vpr_core::stats::median;

#[cfg(test)]
mod tests {
    use super::*;

    /// Five queries over a 30-image database with known answers:
    /// q0 correct at rank 1, q1 first correct at rank 3, q2 at rank 7, q3 at rank 15,
    /// q4 never; q5 has no positive at all.
    fn fixture() -> (Vec<Vec<usize>>, Vec<Vec<usize>>) {
        let base: Vec<usize> = (0..25).collect();
        let rankings = vec![base.clone(); 6];
        let positives = vec![
            vec![0, 1, 29], // ranks 1 and 2
            vec![2, 4],     // ranks 3 and 5
            vec![6],        // rank 7
            vec![14, 28],   // rank 15
            vec![27],       // never retrieved
            vec![],         // no positive
        ];
        (rankings, positives)
    }

    #[test]
    fn hand_made_rankings() {
        let (r, p) = fixture();
        let m = compute(&r, &p, 30, &MetricsConfig::default()).unwrap();
        assert_eq!((m.evaluated, m.without_positives), (5, 1));
        assert_eq!(m.recall_at(1), Some(1.0 / 5.0));
        assert_eq!(m.recall_at(5), Some(2.0 / 5.0));
        assert_eq!(m.recall_at(10), Some(3.0 / 5.0));
        assert_eq!(m.recall_at(20), Some(4.0 / 5.0));
        // Precision@1: only q0 -> 1/5. Precision@5: q0 2/5, q1 2/5 -> (0.4+0.4)/5.
        assert!((m.precision_at(1).unwrap() - 0.2).abs() < 1e-12);
        assert!((m.precision_at(5).unwrap() - 0.16).abs() < 1e-12);
        // Precision@10: q0 2, q1 2, q2 1 -> (0.2+0.2+0.1)/5 = 0.1.
        assert!((m.precision_at(10).unwrap() - 0.1).abs() < 1e-12);
        // Precision@20: 2+2+1+1 over 20, /5 -> 0.06.
        assert!((m.precision_at(20).unwrap() - 0.06).abs() < 1e-12);
        assert_eq!(m.outcomes, Outcomes { rank1: 1, rank2_5: 1, rank6_10: 1, rank11_20: 1, not_within_20: 1 });
        assert_eq!(m.recall_curve.len(), 50);
        assert_eq!(m.recall_curve[0], 0.2);
        assert_eq!(m.recall_curve[2], 0.4); // N = 3
        assert_eq!(m.recall_curve[1], 0.2); // N = 2
        assert_eq!(m.recall_curve[14], 0.8); // N = 15
        assert_eq!(m.recall_curve[49], 0.8); // the ranking has only 25 entries
    }

    #[test]
    fn short_rankings_and_large_n() {
        // Ranking of length 2 with one correct: Precision@5 = 1/5, not 1/2.
        let m = compute(&[vec![3, 1]], &[vec![1]], 5, &MetricsConfig { ns: vec![5, 100], curve_max: 3 }).unwrap();
        assert_eq!(m.precision_at(5), Some(0.2));
        assert_eq!(m.recall_at(100), Some(1.0));
        assert_eq!(m.recall_curve, vec![0.0, 1.0, 1.0]);
        assert_eq!(m.outcomes.rank2_5, 1);
    }

    #[test]
    fn no_positives_and_bad_rankings() {
        let m = compute(&[vec![0]], &[vec![]], 1, &MetricsConfig::default()).unwrap();
        assert_eq!((m.evaluated, m.without_positives), (0, 1));
        assert!(m.recall_at(1).unwrap().is_nan());
        assert!(compute(&[vec![0, 0]], &[vec![0]], 1, &MetricsConfig::default())
            .unwrap_err()
            .to_string()
            .contains("repeats"));
        assert!(compute(&[vec![5]], &[vec![0]], 1, &MetricsConfig::default()).is_err());
        assert!(compute(&[], &[vec![0]], 1, &MetricsConfig::default()).is_err());
        assert!(compute(&[vec![0]], &[vec![0]], 1, &MetricsConfig { ns: vec![0], curve_max: 1 }).is_err());
    }

    #[test]
    fn median_values() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[f64::NAN, 1.0]), Some(1.0));
    }
}
