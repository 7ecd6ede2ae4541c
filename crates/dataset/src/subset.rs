//! Dropping images that cannot take part in an evaluation — a missing file, an image that does
//! not decode, an item without a position where the ground truth needs one — while keeping every
//! index consistent and remembering why each one left.
//!
//! Counting convention (stated in every report): an excluded *query* leaves every denominator
//! and is counted under its reason; an excluded *database* image can never be retrieved, so a
//! query whose only positives were excluded images ends up "without positives" and is counted
//! there, like any other query with no positive.

use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, Positives, ThresholdPositives};

/// Why an item was left out.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "detail")]
pub enum Reason {
    /// The file does not exist (or is not a regular file).
    Missing,
    /// The file exists but could not be decoded or described (the message says why).
    Unreadable(String),
    /// The ground truth is computed from positions and this item has none.
    NoPosition,
}

impl Reason {
    /// A short name for counts ("missing", "unreadable", "no_position").
    pub fn key(&self) -> &'static str {
        match self {
            Reason::Missing => "missing",
            Reason::Unreadable(_) => "unreadable",
            Reason::NoPosition => "no_position",
        }
    }
}

/// One excluded item: its index in the original dataset, its path and the reason.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Excluded {
    pub index: usize,
    pub path: String,
    pub reason: Reason,
}

/// A dataset restricted to the usable items, with the maps back to the original indices.
#[derive(Debug, Clone, PartialEq)]
pub struct Subset {
    pub dataset: Dataset,
    /// `db_map[i]` = original database index of subset database item i.
    pub db_map: Vec<usize>,
    /// `query_map[i]` = original query index of subset query i.
    pub query_map: Vec<usize>,
    pub excluded_db: Vec<Excluded>,
    pub excluded_queries: Vec<Excluded>,
}

/// Keep the database items and queries for which `keep_db` / `keep_query` return `None`; the
/// others are excluded with the returned reason. Explicit positives are remapped (positives that
/// point at excluded database images are dropped).
///
/// In a leave-one-out dataset a query is a database image: an image excluded on either side is
/// excluded on both, so the queries stay the database.
pub fn subset(
    ds: &Dataset,
    mut keep_db: impl FnMut(usize) -> Option<Reason>,
    mut keep_query: impl FnMut(usize) -> Option<Reason>,
) -> Subset {
    if ds.leave_one_out {
        let reasons: Vec<Option<Reason>> = (0..ds.db.len()).map(|i| keep_db(i).or_else(|| keep_query(i))).collect();
        let (r1, r2) = (reasons.clone(), reasons);
        return subset_unchecked(ds, move |i| r1[i].clone(), move |i| r2[i].clone());
    }
    subset_unchecked(ds, keep_db, keep_query)
}

fn subset_unchecked(
    ds: &Dataset,
    mut keep_db: impl FnMut(usize) -> Option<Reason>,
    mut keep_query: impl FnMut(usize) -> Option<Reason>,
) -> Subset {
    let mut excluded_db = Vec::new();
    let mut db_map = Vec::new();
    for i in 0..ds.db.len() {
        match keep_db(i) {
            None => db_map.push(i),
            Some(reason) => excluded_db.push(Excluded { index: i, path: ds.db[i].path.clone(), reason }),
        }
    }
    let mut excluded_queries = Vec::new();
    let mut query_map = Vec::new();
    for i in 0..ds.queries.len() {
        match keep_query(i) {
            None => query_map.push(i),
            Some(reason) => excluded_queries.push(Excluded { index: i, path: ds.queries[i].path.clone(), reason }),
        }
    }
    // Original database index -> new index, for remapping positive lists.
    let mut new_db = vec![usize::MAX; ds.db.len()];
    for (n, &o) in db_map.iter().enumerate() {
        new_db[o] = n;
    }
    let remap = |lists: &[Vec<usize>]| -> Vec<Vec<usize>> {
        query_map
            .iter()
            .map(|&q| lists[q].iter().filter_map(|&d| Some(new_db[d]).filter(|&n| n != usize::MAX)).collect())
            .collect()
    };
    let positives = ds.positives.as_ref().map(|p| match p {
        Positives::Fixed(l) => Positives::Fixed(remap(l)),
        Positives::PerThreshold(v) => Positives::PerThreshold(
            v.iter().map(|t| ThresholdPositives { threshold: t.threshold, positives: remap(&t.positives) }).collect(),
        ),
    });
    let dataset = Dataset {
        name: ds.name.clone(),
        db: db_map.iter().map(|&i| ds.db[i].clone()).collect(),
        queries: query_map.iter().map(|&i| ds.queries[i].clone()).collect(),
        positives,
        default_threshold: ds.default_threshold,
        leave_one_out: ds.leave_one_out,
    };
    Subset { dataset, db_map, query_map, excluded_db, excluded_queries }
}

/// Whether evaluating `ds` at the given thresholds needs item positions (any threshold without
/// an annotated list).
pub fn needs_positions(ds: &Dataset, thresholds: &[f64], source: crate::truth::TruthSource) -> bool {
    use crate::truth::TruthSource;
    match (source, &ds.positives) {
        (TruthSource::Coordinates, _) | (_, None) => true,
        (TruthSource::Annotations, Some(_)) => false,
        (TruthSource::Auto, Some(Positives::Fixed(_))) => false,
        (TruthSource::Auto, Some(p)) => thresholds.iter().any(|&d| p.at(d).is_none()),
    }
}

/// Counts of excluded items by reason, e.g. `[("missing", 1), ("unreadable", 2)]` (only non-zero).
pub fn counts(ex: &[Excluded]) -> Vec<(&'static str, usize)> {
    ["missing", "unreadable", "no_position"]
        .into_iter()
        .map(|k| (k, ex.iter().filter(|e| e.reason.key() == k).count()))
        .filter(|&(_, n)| n > 0)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Item;

    #[test]
    fn remaps_positives_and_records_reasons() {
        let ds = Dataset {
            name: "t".into(),
            db: (0..4).map(|i| Item::new(format!("d{i}"))).collect(),
            queries: (0..3).map(|i| Item::new(format!("q{i}"))).collect(),
            positives: Some(Positives::Fixed(vec![vec![1], vec![2, 3], vec![0]])),
            default_threshold: None,
            leave_one_out: false,
        };
        let s = subset(&ds, |i| (i == 1).then_some(Reason::Missing), |q| (q == 2).then(|| Reason::Unreadable("x".into())));
        assert_eq!(s.db_map, vec![0, 2, 3]);
        assert_eq!(s.query_map, vec![0, 1]);
        // q0's only positive (d1) is gone: it becomes a query without positives.
        assert_eq!(s.dataset.positives, Some(Positives::Fixed(vec![vec![], vec![1, 2]])));
        assert_eq!(s.excluded_db[0].path, "d1");
        assert_eq!(counts(&s.excluded_queries), vec![("unreadable", 1)]);
        s.dataset.validate().unwrap();
    }
}
