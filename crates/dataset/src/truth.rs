//! Ground truth: which database images count as correct for each query.
//!
//! Two definitions exist and the evaluator can use either: *coordinates* (every database image
//! within D of the query, found with `vpr_geo`'s radius search) and *annotations* (the lists a
//! dataset's authors published). They need not agree — Daejeon520's author lists include
//! panoramas up to ~1.2 D away — so [`agreement`] measures how far they differ.

use vpr_geo::Position;

use crate::dataset::Dataset;
use crate::error::{DatasetError, Result};

/// Which ground truth to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TruthSource {
    /// Distance from the item positions.
    Coordinates,
    /// The dataset's explicit positives (error if it has none for the threshold).
    Annotations,
    /// Annotations where the dataset has them for the threshold, else coordinates.
    #[default]
    Auto,
}

/// Which definition was actually applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TruthUsed {
    Coordinates,
    Annotations,
}

fn positions(items: &[crate::dataset::Item], kind: &str) -> Result<Vec<Position>> {
    items
        .iter()
        .enumerate()
        .map(|(i, it)| {
            it.position.ok_or_else(|| DatasetError::Invalid(format!("{kind} item {i} ({}) has no position", it.path)))
        })
        .collect()
}

/// For each query, the sorted database indices within `d` (metres, or frames for sequences).
pub fn from_positions(ds: &Dataset, d: f64) -> Result<Vec<Vec<usize>>> {
    Ok(from_positions_multi(ds, &[d])?.pop().expect("one threshold"))
}

/// [`from_positions`] for several thresholds, converting and projecting the positions once.
pub fn from_positions_multi(ds: &Dataset, thresholds: &[f64]) -> Result<Vec<Vec<Vec<usize>>>> {
    let db = positions(&ds.db, "database")?;
    let q = positions(&ds.queries, "query")?;
    let search = vpr_geo::RadiusSearch::new(&db, &q)?;
    thresholds.iter().map(|&d| Ok(search.within(d)?)).collect()
}

/// Ground truth at threshold `d` from the chosen source. With [`TruthSource::Auto`], a
/// dataset's fixed (threshold-free) list or its list for exactly `d` wins over coordinates.
pub fn ground_truth(ds: &Dataset, d: f64, source: TruthSource) -> Result<(Vec<Vec<usize>>, TruthUsed)> {
    Ok(ground_truths(ds, &[d], source)?.pop().expect("one threshold"))
}

/// Restrictions on positives beyond the distance.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TruthFilter {
    /// A database image counts only if its heading is within this many degrees of the query's
    /// (when both headings are known): a street view looking the other way at the same spot shows
    /// another scene. None: headings are ignored.
    pub heading_tolerance_deg: Option<f64>,
}

/// [`ground_truth`] for several thresholds; the coordinate search is prepared once.
pub fn ground_truths(
    ds: &Dataset,
    thresholds: &[f64],
    source: TruthSource,
) -> Result<Vec<(Vec<Vec<usize>>, TruthUsed)>> {
    ground_truths_filtered(ds, thresholds, source, &TruthFilter::default())
}

/// [`ground_truths`] with a [`TruthFilter`]. A leave-one-out dataset's positives never include a
/// query's excluded images (its own panorama and those declared identical,
/// [`crate::protocol::exclusions`]).
pub fn ground_truths_filtered(
    ds: &Dataset,
    thresholds: &[f64],
    source: TruthSource,
    filter: &TruthFilter,
) -> Result<Vec<(Vec<Vec<usize>>, TruthUsed)>> {
    let lists = ground_truths_unfiltered(ds, thresholds, source)?;
    let excluded = ds.leave_one_out.then(|| crate::protocol::exclusions(ds));
    let heading_ok = |q: usize, d: usize| match (filter.heading_tolerance_deg, ds.queries[q].heading_deg, ds.db[d].heading_deg) {
        (Some(tol), Some(a), Some(b)) => crate::protocol::heading_difference(f64::from(a), f64::from(b)) <= tol + 1e-9,
        _ => true,
    };
    Ok(lists
        .into_iter()
        .map(|(lists, used)| {
            let lists = lists
                .into_iter()
                .enumerate()
                .map(|(q, mut l)| {
                    if let Some(ex) = &excluded {
                        l.retain(|d| ex[q].binary_search(d).is_err());
                    }
                    if used == TruthUsed::Coordinates {
                        l.retain(|&d| heading_ok(q, d));
                    }
                    l
                })
                .collect();
            (lists, used)
        })
        .collect())
}

fn ground_truths_unfiltered(
    ds: &Dataset,
    thresholds: &[f64],
    source: TruthSource,
) -> Result<Vec<(Vec<Vec<usize>>, TruthUsed)>> {
    let annotated = |d: f64| ds.positives.as_ref().and_then(|p| p.at(d));
    let uses_coords =
        |d: f64| source == TruthSource::Coordinates || (source == TruthSource::Auto && annotated(d).is_none());
    let coord_ds: Vec<f64> = thresholds.iter().copied().filter(|&d| uses_coords(d)).collect();
    let mut coords = if coord_ds.is_empty() { Vec::new() } else { from_positions_multi(ds, &coord_ds)? }.into_iter();
    thresholds
        .iter()
        .map(|&d| {
            if uses_coords(d) {
                Ok((coords.next().expect("computed above"), TruthUsed::Coordinates))
            } else if let Some(a) = annotated(d) {
                Ok((a.to_vec(), TruthUsed::Annotations))
            } else {
                Err(DatasetError::Invalid(format!("{} has no annotated positives for threshold {d}", ds.name)))
            }
        })
        .collect()
}

/// How two ground truths for the same queries compare (`derived` is treated as the prediction
/// and `reference` as the truth for precision/recall).
#[derive(Debug, Clone, PartialEq)]
pub struct Agreement {
    pub queries: usize,
    /// Queries whose two sets are equal (both empty counts as equal).
    pub identical: usize,
    /// Mean over queries of |A ∩ B| / |A ∪ B| (1 when both are empty).
    pub mean_jaccard: f64,
    /// Pooled |A ∩ B| / |A|: share of derived positives that the reference also lists.
    pub precision: f64,
    /// Pooled |A ∩ B| / |B|: share of reference positives that the derivation finds.
    pub recall: f64,
    pub derived_pairs: usize,
    pub reference_pairs: usize,
    pub common_pairs: usize,
}

impl Agreement {
    /// Fraction of queries with identical sets.
    pub fn identical_fraction(&self) -> f64 {
        self.identical as f64 / self.queries.max(1) as f64
    }
}

/// Compare two ground truths query by query.
pub fn agreement(derived: &[Vec<usize>], reference: &[Vec<usize>]) -> Result<Agreement> {
    if derived.len() != reference.len() {
        return Err(DatasetError::Invalid(format!("{} vs {} queries", derived.len(), reference.len())));
    }
    let (mut identical, mut jac, mut dp, mut rp, mut cp) = (0, 0.0, 0, 0, 0);
    for (a, b) in derived.iter().zip(reference) {
        let (mut a, mut b) = (a.clone(), b.clone());
        a.sort_unstable();
        a.dedup();
        b.sort_unstable();
        b.dedup();
        let common = a.iter().filter(|x| b.binary_search(x).is_ok()).count();
        let union = a.len() + b.len() - common;
        identical += usize::from(a == b);
        jac += if union == 0 { 1.0 } else { common as f64 / union as f64 };
        (dp, rp, cp) = (dp + a.len(), rp + b.len(), cp + common);
    }
    let n = derived.len();
    Ok(Agreement {
        queries: n,
        identical,
        mean_jaccard: jac / n.max(1) as f64,
        precision: cp as f64 / dp.max(1) as f64,
        recall: cp as f64 / rp.max(1) as f64,
        derived_pairs: dp,
        reference_pairs: rp,
        common_pairs: cp,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Leave-one-out positives: within D, same view direction, never the query's own panorama or
    /// a panorama declared identical.
    #[test]
    fn leave_one_out_positives() {
        let ds = crate::protocol::tests::loo_manifest();
        let f = TruthFilter { heading_tolerance_deg: Some(45.0) };
        let (p, used) = ground_truths_filtered(&ds, &[25.0], TruthSource::Coordinates, &f).unwrap().pop().unwrap();
        assert_eq!(used, TruthUsed::Coordinates);
        // a0 (p0, heading 0): b0 (p1, 5.6 m, heading 0) and d0 (11 m); not a90 (own panorama),
        // not b90 (other direction), not c0 (p2 is declared the same capture as p0).
        assert_eq!(p[0], vec![2, 5]);
        assert_eq!(p[1], vec![3], "a90 matches only b90");
        assert_eq!(p[4], vec![2, 5], "c0: p0 is excluded for it as well");
        let (all, _) = ground_truths_filtered(&ds, &[25.0], TruthSource::Coordinates, &TruthFilter::default()).unwrap().pop().unwrap();
        assert_eq!(all[0], vec![2, 3, 5], "without a heading tolerance, b90 counts");
    }

    #[test]
    fn agreement_by_hand() {
        let a = vec![vec![1, 2], vec![], vec![3], vec![5, 6, 7]];
        let b = vec![vec![1, 2], vec![], vec![4], vec![6, 7]];
        let g = agreement(&a, &b).unwrap();
        assert_eq!((g.queries, g.identical), (4, 2));
        assert!((g.mean_jaccard - (1.0 + 1.0 + 0.0 + 2.0 / 3.0) / 4.0).abs() < 1e-12);
        assert_eq!((g.derived_pairs, g.reference_pairs, g.common_pairs), (6, 5, 4));
        assert!((g.precision - 4.0 / 6.0).abs() < 1e-12 && (g.recall - 0.8).abs() < 1e-12);
        assert!(agreement(&a, &b[..2]).is_err());
    }
}
