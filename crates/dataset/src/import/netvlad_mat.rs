//! NetVLAD benchmark ground truth (`pitts30k_test.mat`, `pitts250k_val.mat`, `tokyo247.mat`,
//! ...): a MAT-file holding one struct `dbStruct` with `dbImageFns` / `qImageFns` (cells of
//! image paths), `utmDb` / `utmQ` (2 x N UTM metres) and `posDistThr` (the positive distance,
//! 25 m). The image paths are relative to the file's folder; the queries live in a subfolder
//! (`queries_real/` for Pittsburgh, `247query_subset_v2/` for Tokyo 24/7), found by looking for
//! the first query image, else the dataset's usual one.
//!
//! The files do not record the UTM zone: Pittsburgh (17N) and Tokyo (54N) are recognised by
//! name, anything else takes the zone in [`NetVladMatOptions`].

use std::path::Path;

use vpr_geo::{Position, UtmZone};

use crate::dataset::{Dataset, Item};
use crate::error::{DatasetError, Result};
use crate::mat5::{self, MatValue};

/// Options for [`import`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NetVladMatOptions {
    /// UTM zone of the coordinates; `None` = infer from the file or set name.
    pub zone: Option<UtmZone>,
}

/// Query folders of the NetVLAD benchmarks, tried in order (`""`: beside the database images).
const QUERY_DIRS: &[&str] = &["queries_real", "247query_subset_v2", "query", "queries", ""];

/// Import one dbStruct MAT-file.
pub fn import(mat: &Path, opts: &NetVladMatOptions) -> Result<Dataset> {
    let bytes = std::fs::read(mat).map_err(|e| DatasetError::io(mat, e))?;
    let vars = mat5::read(&bytes).map_err(|m| DatasetError::format(mat, m))?;
    let bad = |m: String| DatasetError::format(mat, m);
    let db_struct = vars
        .iter()
        .find(|(n, _)| n == "dbStruct")
        .or_else(|| vars.iter().find(|(_, v)| matches!(v, MatValue::Struct { .. })))
        .map(|(_, v)| v)
        .ok_or_else(|| bad(format!("no dbStruct variable (variables: {})", vars.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(", "))))?;
    let field = |name: &str| db_struct.field(name).ok_or_else(|| bad(format!("dbStruct has no field {name}")));
    let stem = mat.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    let which = field("whichSet").ok().and_then(MatValue::as_string).unwrap_or_default();
    let zone = opts
        .zone
        .or_else(|| super::patchnetvlad::known_zone(&stem))
        .ok_or_else(|| bad(format!("the UTM zone of '{stem}' is not known (Pittsburgh and Tokyo are); give it (`--format netvlad-mat:17N`)")))?;
    let db_names = names(field("dbImageFns")?).map_err(|m| bad(format!("dbImageFns: {m}")))?;
    let q_names = names(field("qImageFns")?).map_err(|m| bad(format!("qImageFns: {m}")))?;
    let db_utm = utm(field("utmDb")?, db_names.len()).map_err(|m| bad(format!("utmDb: {m}")))?;
    let q_utm = utm(field("utmQ")?, q_names.len()).map_err(|m| bad(format!("utmQ: {m}")))?;
    let threshold = field("posDistThr").ok().and_then(MatValue::as_scalar);
    let root = mat.parent().unwrap_or(Path::new("."));
    let usual = if stem.to_ascii_lowercase().starts_with("tokyo") { "247query_subset_v2" } else { "queries_real" };
    let qdir = q_names
        .first()
        .and_then(|first| QUERY_DIRS.iter().find(|d| root.join(d).join(first).is_file()))
        .copied()
        .unwrap_or(usual);
    let items = |names: Vec<String>, utm: Vec<[f64; 2]>, dir: &str| -> Result<Vec<Item>> {
        names
            .into_iter()
            .zip(utm)
            .map(|(n, [east, north])| {
                let p = Position::Utm { east, north, zone: zone.number, north_hemisphere: zone.north };
                p.validate().map_err(|e| bad(format!("{n}: {e}")))?;
                let path = if dir.is_empty() { n } else { format!("{dir}/{n}") };
                Ok(Item::new(path).at(p))
            })
            .collect()
    };
    let name = if which.is_empty() { stem.clone() } else { format!("{stem} ({which})") };
    Ok(Dataset {
        name,
        db: items(db_names, db_utm, "")?,
        queries: items(q_names, q_utm, qdir)?,
        positives: None,
        default_threshold: threshold,
        leave_one_out: false,
    })
}

/// The strings of a cell of char arrays.
fn names(v: &MatValue) -> std::result::Result<Vec<String>, String> {
    match v {
        MatValue::Cell { items, .. } => items
            .iter()
            .enumerate()
            .map(|(i, s)| s.as_string().filter(|s| !s.is_empty()).ok_or_else(|| format!("entry {} is not a file name", i + 1)))
            .collect(),
        _ => Err("not a cell of file names".into()),
    }
}

/// The `(east, north)` columns of a 2 x N (or N x 2) numeric array with N = `n`.
fn utm(v: &MatValue, n: usize) -> std::result::Result<Vec<[f64; 2]>, String> {
    let MatValue::Numeric { dims, data } = v else { return Err("not a numeric array".into()) };
    match dims.as_slice() {
        [2, m] if *m == n => Ok(data.chunks_exact(2).map(|c| [c[0], c[1]]).collect()),
        [m, 2] if *m == n => Ok((0..n).map(|i| [data[i], data[n + i]]).collect()),
        _ => Err(format!("dimensions {dims:?}, expected 2 x {n} (one column per image)")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
    }

    /// Files written by scipy's `savemat` (tests/data/make_netvlad_mat.py), plain and compressed.
    #[test]
    fn reads_scipy_written_db_structs() {
        for f in ["pitts_toy.mat", "pitts_toy_compressed.mat"] {
            let ds = import(&fixture(f), &NetVladMatOptions::default()).unwrap_or_else(|e| panic!("{f}: {e}"));
            ds.validate().unwrap();
            assert_eq!(ds.db.len(), 4, "{f}");
            assert_eq!(ds.db[3].path, "001/001000_pitch2_yaw12.jpg");
            assert_eq!(ds.db[2].position, Some(Position::Utm { east: 584012.5, north: 4477003.0, zone: 17, north_hemisphere: true }));
            assert_eq!(ds.queries.iter().map(|i| i.path.as_str()).collect::<Vec<_>>(), ["queries_real/000/000000_pitch1_yaw1.jpg", "queries_real/001/001000_pitch1_yaw3.jpg"]);
            assert_eq!(ds.queries[1].position, Some(Position::Utm { east: 584299.0, north: 4477249.0, zone: 17, north_hemisphere: true }));
            assert_eq!(ds.default_threshold, Some(25.0));
            assert!(ds.name.contains("test"), "{}", ds.name);
        }
        assert_eq!(crate::import::detect(&fixture("pitts_toy.mat")).unwrap(), crate::import::Format::NetVladMat(NetVladMatOptions::default()));
    }

    #[test]
    fn damaged_files_are_errors_not_panics() {
        let real = std::fs::read(fixture("pitts_toy_compressed.mat")).unwrap();
        let plain = std::fs::read(fixture("pitts_toy.mat")).unwrap();
        let d = tempfile::tempdir().unwrap();
        // Every truncation and a spread of flipped bytes of both files: never a panic.
        for bytes in [&real, &plain] {
            for cut in (0..bytes.len()).step_by(7) {
                let _ = mat5::read(&bytes[..cut]);
            }
            for i in (128..bytes.len()).step_by(3) {
                let mut b = bytes.to_vec();
                b[i] ^= 0xa5;
                let _ = mat5::read(&b);
            }
        }
        let p = d.path().join("pitts_cut.mat");
        std::fs::write(&p, &plain[..plain.len() / 2]).unwrap();
        let e = import(&p, &NetVladMatOptions::default()).unwrap_err().to_string();
        assert!(e.contains("pitts_cut.mat"), "{e}");
        let p = d.path().join("unknown.mat");
        std::fs::write(&p, &plain).unwrap();
        let e = import(&p, &NetVladMatOptions::default()).unwrap_err().to_string();
        assert!(e.contains("UTM zone") && e.contains("unknown"), "{e}");
        let ok = import(&p, &NetVladMatOptions { zone: Some(UtmZone { number: 17, north: true }) }).unwrap();
        assert_eq!(ok.db.len(), 4);
    }
}
