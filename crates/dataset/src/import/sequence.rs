//! Two folders holding one traverse each (e.g. `ref/` and `query/` of Gardens Point or Corridor),
//! where image k of one traverse shows the same place as image k of the other. There are no
//! coordinates: positions are frame numbers, and ground truth is "within `tolerance` frames",
//! computed like any distance threshold (the tolerance is stored as the default threshold).

use std::path::Path;

use vpr_geo::Position;

use crate::dataset::{Dataset, Item};
use crate::error::{DatasetError, Result};
use crate::import::{list_images, trailing_number};

/// Import `dir/db_sub` as database and `dir/query_sub` as queries.
pub fn import(dir: &Path, db_sub: &str, query_sub: &str, tolerance: u32) -> Result<Dataset> {
    let db = framed(dir, db_sub)?;
    let queries = framed(dir, query_sub)?;
    Ok(Dataset {
        name: dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        db,
        queries,
        positives: None,
        default_threshold: Some(tolerance.into()),
        leave_one_out: false,
    })
}

/// Items of one folder with `Frame` positions: the number ending each file name, or the
/// position in natural order when some name has no number.
fn framed(dir: &Path, sub: &str) -> Result<Vec<Item>> {
    let paths = list_images(dir, sub, false)?;
    if paths.is_empty() {
        return Err(DatasetError::format(&dir.join(sub), "no images in sequence folder"));
    }
    let nums: Option<Vec<i64>> = paths.iter().map(|p| trailing_number(p)).collect();
    let nums = nums.unwrap_or_else(|| (0..paths.len() as i64).collect());
    Ok(paths.into_iter().zip(nums).map(|(p, n)| Item::new(p).at(Position::Frame(n))).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::tests::data;

    #[test]
    fn gardens_point_folders() {
        let ds = import(&data("gardens-point-mini"), "ref", "query", 0).unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (10, 10));
        assert_eq!(ds.db[9].path, "ref/9.jpg");
        assert_eq!(ds.queries[9].position, Some(Position::Frame(9)));
        assert_eq!(ds.default_threshold, Some(0.0));
        assert!(import(&data("gardens-point-mini"), "nope", "query", 0).is_err());
    }
}
