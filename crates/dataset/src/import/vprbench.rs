//! VPR-Bench datasets: `ref/` and `query/` folders of `0000000.jpg ...` and
//! `ground_truth_new.npy`, a numpy object array of rows `[query_index, [positive ref indices]]`
//! saved with `allow_pickle=True`. A positive list `[-1]` marks a query whose place is not in
//! the reference set (VPR-Bench's "true negative" queries, e.g. all 200 extra queries of
//! GardensPoint_TN); it becomes an empty list, so the evaluator reports the query as having no
//! positive.

use std::path::Path;

use crate::dataset::{Dataset, Item, Positives};
use crate::error::{DatasetError, Result};
use crate::import::list_images;
use crate::npy_object::read_object_array;
use vpr_data::pickle::Value;

/// The rows of a `ground_truth_new.npy`: `(query index, positive reference indices)`.
pub fn read_ground_truth(path: &Path) -> Result<Vec<(usize, Vec<usize>)>> {
    let arr = read_object_array(path)?;
    if arr.shape.len() != 2 || arr.shape[1] != 2 {
        return Err(DatasetError::format(path, format!("shape {:?}, expected (n, 2)", arr.shape)));
    }
    let index = |v: &Value, row: usize| -> Result<usize> {
        match v {
            Value::Int(i) if *i >= 0 => Ok(*i as usize),
            other => Err(DatasetError::format(path, format!("row {row}: {other:?} is not an index"))),
        }
    };
    arr.items
        .chunks_exact(2)
        .enumerate()
        .map(|(row, pair)| {
            let q = index(&pair[0], row)?;
            let values: &[Value] = match &pair[1] {
                v @ Value::Int(_) => std::slice::from_ref(v),
                v => arr
                    .pickle
                    .list(v)
                    .ok_or_else(|| DatasetError::format(path, format!("row {row}: positives are not a list")))?,
            };
            let pos =
                values.iter().filter(|x| **x != Value::Int(-1)).map(|x| index(x, row)).collect::<Result<Vec<_>>>()?;
            Ok((q, pos))
        })
        .collect()
}

/// Import a VPR-Bench dataset folder.
pub fn import(dir: &Path) -> Result<Dataset> {
    let gt_path = dir.join("ground_truth_new.npy");
    let rows = read_ground_truth(&gt_path)?;
    let db = list_images(dir, "ref", false)?;
    let q = list_images(dir, "query", false)?;
    let mut positives = vec![Vec::new(); q.len()];
    for (row, (qi, mut p)) in rows.into_iter().enumerate() {
        if qi >= q.len() {
            return Err(DatasetError::format(
                &gt_path,
                format!("row {row}: query {qi}, but query/ has {} images", q.len()),
            ));
        }
        if let Some(bad) = p.iter().find(|&&i| i >= db.len()) {
            return Err(DatasetError::format(
                &gt_path,
                format!("row {row}: reference {bad}, but ref/ has {} images", db.len()),
            ));
        }
        p.sort_unstable();
        p.dedup();
        positives[qi] = p;
    }
    // VPR-Bench sets are traverses with numbered frames: the numbers give frame positions, so
    // a frame-tolerance sweep and frame errors are possible beside the shipped lists.
    let mut db: Vec<Item> = db.into_iter().map(Item::new).collect();
    let mut queries: Vec<Item> = q.into_iter().map(Item::new).collect();
    super::correspondence::frame_positions(&mut db);
    super::correspondence::frame_positions(&mut queries);
    Ok(Dataset {
        name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        db,
        queries,
        positives: Some(Positives::Fixed(positives)),
        default_threshold: None,
        leave_one_out: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::tests::data;

    /// Corridor's pickled ground truth equals its plain-text copy gt.csv.
    #[test]
    fn corridor_npy_matches_gt_csv() {
        let ds = import(&data("corridor")).unwrap();
        let csv = crate::import::correspondence::import(&data("corridor")).unwrap();
        assert_eq!(ds.positives, csv.positives);
        // Both take frame positions from the numbered file names.
        assert_eq!(ds.db, csv.db);
        assert_eq!(ds.queries[5].position, Some(vpr_geo::Position::Frame(5)));
        let Some(Positives::Fixed(p)) = &ds.positives else { panic!() };
        assert_eq!(p[0], vec![0, 1, 2]);
        assert_eq!(p[5], vec![3, 4, 5, 6, 7]);
    }

    /// Every VPR-Bench ground truth shipped here parses, with the documented row counts and
    /// query indices 0..n in order.
    #[test]
    fn all_vprbench_ground_truths_parse() {
        let expect = [
            ("17places", 406),
            ("CrossSeason_CoHOG_Dataset", 191),
            ("ESSEX3IN1_dataset", 210),
            ("GardensPointWalking", 200),
            ("GardensPoint_TN", 400),
            ("Living", 32),
            ("Nordland", 2760),
            ("Pittsburgh", 1000),
            ("SPEDTEST", 607),
            ("Synthia-NightToFall", 813),
            ("Tokyo247", 315),
            ("inria_holidays", 300),
        ];
        for (name, n) in expect {
            let p = data("ground-truth-only/VPRBench_gt").join(name).join("ground_truth_new.npy");
            let rows = read_ground_truth(&p).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(rows.len(), n, "{name}");
            assert!(rows.iter().enumerate().all(|(i, (q, _))| *q == i), "{name}: rows not in query order");
            let total: usize = rows.iter().map(|r| r.1.len()).sum();
            let none = rows.iter().filter(|r| r.1.is_empty()).count();
            println!("VPR-Bench {name}: {n} queries, {total} positives, {none} queries without a positive");
            if name == "GardensPoint_TN" {
                assert_eq!(none, 200, "the 200 true-negative queries");
            } else {
                assert_eq!(none, 0, "{name}");
            }
        }
    }

    #[test]
    fn non_object_npy_is_a_clear_error() {
        let p = data("reference-outputs/lite0_coffee224_logits.npy");
        let err = read_ground_truth(&p).unwrap_err().to_string();
        assert!(err.contains("lite0_coffee224_logits.npy") && err.contains("'<f4'"), "{err}");
    }
}
