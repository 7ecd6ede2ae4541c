//! `gt.csv` correspondence files: a header, then one row per query giving the query (a path or
//! an index) and its positive references (space-separated paths or indices). This is how the
//! Gardens Point mini set (`query/i.jpg,ref/i.jpg`), Nordland thumbnails
//! (`winter/images-X.png,summer/images-X.png`) and VPR-Bench's Corridor copy
//! (`query_index,positive_ref_indices`) record their ground truth. None has GPS; when every file
//! name ends in a number, positions are that frame number so frame tolerances can be applied too.

use std::collections::HashMap;
use std::path::Path;

use vpr_geo::Position;

use crate::dataset::{Dataset, Item, Positives};
use crate::error::{DatasetError, Result};
use crate::import::{list_images, read_csv, trailing_number};

/// Import `dir/gt.csv` (paths resolved against `dir` or, as for Nordland, one of its subfolders).
pub fn import(dir: &Path) -> Result<Dataset> {
    let path = dir.join("gt.csv");
    let (head, rows) = read_csv(&path, true)?;
    let head = head.unwrap_or_default();
    if head.len() < 2 {
        return Err(DatasetError::parse(&path, 1, "expected a header with a query and a positives column"));
    }
    if rows.is_empty() {
        return Err(DatasetError::parse(&path, 1, "no rows after the header: no query has ground truth"));
    }
    if let Some(r) = rows.iter().find(|r| r.fields.len() < 2) {
        return Err(DatasetError::parse(&path, r.line, "row lacks the positives column"));
    }
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let mut ds = if head[0].to_ascii_lowercase().contains("index") {
        by_index(dir, &path, &rows)?
    } else {
        by_path(dir, &path, &rows)?
    };
    ds.name = name;
    frame_positions(&mut ds.db);
    frame_positions(&mut ds.queries);
    Ok(ds)
}

/// Rows of indices into the sorted `ref/` and `query/` folders.
fn by_index(dir: &Path, path: &Path, rows: &[super::Record]) -> Result<Dataset> {
    let db = list_images(dir, "ref", false)?;
    let q = list_images(dir, "query", false)?;
    let mut positives = vec![Vec::new(); q.len()];
    let idx = |s: &str, line: u64, what: &str, max: usize| -> Result<usize> {
        let i: usize = s.parse().map_err(|_| DatasetError::parse(path, line, format!("{what} '{s}' is not an index")))?;
        if i >= max {
            return Err(DatasetError::parse(path, line, format!("{what} {i} out of range (folder has {max} images)")));
        }
        Ok(i)
    };
    for r in rows {
        let qi = idx(&r.fields[0], r.line, "query index", q.len())?;
        let mut p = r.fields[1]
            .split_whitespace()
            .map(|s| idx(s, r.line, "reference index", db.len()))
            .collect::<Result<Vec<_>>>()?;
        p.sort_unstable();
        p.dedup();
        positives[qi] = p;
    }
    Ok(Dataset {
        name: String::new(),
        db: db.into_iter().map(Item::new).collect(),
        queries: q.into_iter().map(Item::new).collect(),
        positives: Some(Positives::Fixed(positives)),
        default_threshold: None,
        leave_one_out: false,
    })
}

/// Rows of paths; the database is the folder of the references when it exists on disk.
fn by_path(dir: &Path, path: &Path, rows: &[super::Record]) -> Result<Dataset> {
    let prefix = base_prefix(dir, &rows[0].fields[0]);
    let first_ref = rows[0].fields[1].split_whitespace().next().unwrap_or("");
    let ref_folder = first_ref.rsplit_once('/').map(|(d, _)| format!("{prefix}{d}"));
    let mut db: Vec<String> = match &ref_folder {
        Some(f) if dir.join(f).is_dir() => list_images(dir, f, false)?,
        _ => Vec::new(),
    };
    let listed = !db.is_empty();
    let mut index: HashMap<String, usize> = db.iter().enumerate().map(|(i, p)| (p.clone(), i)).collect();
    let mut queries = Vec::with_capacity(rows.len());
    let mut positives = Vec::with_capacity(rows.len());
    for r in rows {
        queries.push(Item::new(format!("{prefix}{}", r.fields[0])));
        let mut p = Vec::new();
        for s in r.fields[1].split_whitespace() {
            let full = format!("{prefix}{s}");
            let i = match index.get(&full) {
                Some(&i) => i,
                None if listed => {
                    return Err(DatasetError::parse(
                        path,
                        r.line,
                        format!("reference '{s}' is not in {}", ref_folder.as_deref().unwrap_or("")),
                    ))
                }
                None => {
                    db.push(full.clone());
                    index.insert(full, db.len() - 1);
                    db.len() - 1
                }
            };
            p.push(i);
        }
        p.sort_unstable();
        p.dedup();
        positives.push(p);
    }
    Ok(Dataset {
        name: String::new(),
        db: db.into_iter().map(Item::new).collect(),
        queries,
        positives: Some(Positives::Fixed(positives)),
        default_threshold: None,
        leave_one_out: false,
    })
}

/// `""` if `sample` exists under `dir`, else `"sub/"` for the one subfolder that holds it
/// (Nordland's gt.csv names `winter/...` inside `nordland_trimmed/`); `""` if neither.
fn base_prefix(dir: &Path, sample: &str) -> String {
    if dir.join(sample).exists() {
        return String::new();
    }
    let mut subs: Vec<String> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir() && e.path().join(sample).exists())
        .map(|e| format!("{}/", e.file_name().to_string_lossy()))
        .collect();
    subs.sort();
    subs.into_iter().next().unwrap_or_default()
}

/// Give every item `Frame(n)` if every file name ends in a number.
/// Frame positions from the numbers ending the file names, when every name has one.
pub(crate) fn frame_positions(items: &mut [Item]) {
    let nums: Option<Vec<i64>> = items.iter().map(|i| trailing_number(&i.path)).collect();
    if let Some(nums) = nums {
        for (it, n) in items.iter_mut().zip(nums) {
            it.position = Some(Position::Frame(n));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::tests::data;

    /// The `dataset_import` fuzz target's finding: a gt.csv of a header and no rows indexed the
    /// first row; now it is an error naming the file.
    #[test]
    fn fuzz_finding_a_header_without_rows_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("gt.csv"), include_bytes!("../../tests/fuzz-regressions/gt-csv-header-only.csv")).unwrap();
        let err = import(dir.path()).err().unwrap().to_string();
        assert!(err.contains("gt.csv") && err.contains("no rows"), "{err}");
    }

    #[test]
    fn gardens_point_mini_identity() {
        let ds = import(&data("gardens-point-mini")).unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (10, 10));
        let Some(Positives::Fixed(p)) = &ds.positives else { panic!() };
        for (q, l) in p.iter().enumerate() {
            assert_eq!(ds.queries[q].path, format!("query/{q}.jpg"));
            assert_eq!(l.len(), 1);
            assert_eq!(ds.db[l[0]].path, format!("ref/{q}.jpg"));
        }
        assert_eq!(ds.db[3].position, Some(Position::Frame(3)));
    }

    #[test]
    fn nordland_thumbs_resolve_into_subfolder() {
        let ds = import(&data("nordland-thumbs")).unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (3576, 3576));
        assert_eq!(ds.queries[0].path, "nordland_trimmed/winter/images-00010.png");
        assert_eq!(ds.db[0].path, "nordland_trimmed/summer/images-00010.png");
        assert!(data("nordland-thumbs").join(&ds.db[3575].path).is_file());
        let Some(Positives::Fixed(p)) = &ds.positives else { panic!() };
        assert!(p.iter().enumerate().all(|(q, l)| l == &vec![q]));
        assert_eq!(ds.queries[1].position, Some(Position::Frame(20)));
    }

    #[test]
    fn corridor_index_form() {
        let ds = import(&data("corridor")).unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (111, 111));
        let Some(Positives::Fixed(p)) = &ds.positives else { panic!() };
        assert_eq!(p[0], vec![0, 1, 2]);
        assert_eq!(p[5], vec![3, 4, 5, 6, 7]);
        assert_eq!(p[110], vec![108, 109, 110]);
    }
}
