//! Patch-NetVLAD ground truth: `<name>.npz` holding `utmDb` and `utmQ` (`(n, 2)` UTM metres;
//! integer frame numbers for Nordland) and `posDistThr`, with the image lists
//! `<prefix>_imageNames_index.txt` / `_query.txt` whose rows match the array rows
//! (`pitts30k_test.npz` pairs with `pitts30k_imageNames_*.txt`).
//!
//! The files do not record the UTM zone. Known datasets are recognised by name (Pittsburgh: 17N,
//! Tokyo: 54N); for anything else pass the zone in [`PatchNetVladOptions`].

use std::io::Read;
use std::path::{Path, PathBuf};

use vpr_geo::{Position, UtmZone};

use crate::dataset::{Dataset, Item};
use crate::error::{DatasetError, Result};

/// Options for [`import`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PatchNetVladOptions {
    /// UTM zone of the coordinates; `None` = infer from the dataset name.
    pub zone: Option<UtmZone>,
}

/// Zone of a known Patch-NetVLAD dataset from its file-name prefix.
pub(crate) fn known_zone(stem: &str) -> Option<UtmZone> {
    let s = stem.to_ascii_lowercase();
    if s.starts_with("pitts") {
        Some(UtmZone { number: 17, north: true })
    } else if s.starts_with("tokyo") {
        Some(UtmZone { number: 54, north: true })
    } else {
        None
    }
}

/// Coordinates of one npz member: float UTM, or integer frame numbers.
enum Coords {
    Utm(Vec<[f64; 2]>),
    Frames(Vec<i64>),
}

fn member(zip: &mut zip::ZipArchive<std::fs::File>, npz: &Path, name: &str) -> Result<Vec<u8>> {
    let mut f = zip.by_name(name).map_err(|e| DatasetError::format(npz, format!("member {name}: {e}")))?;
    let mut bytes = Vec::new();
    f.read_to_end(&mut bytes).map_err(|e| DatasetError::io(npz, e))?;
    Ok(bytes)
}

fn coords(bytes: &[u8], npz: &Path, name: &str) -> Result<Coords> {
    let bad = |e: std::io::Error| DatasetError::format(npz, format!("{name}: {e}"));
    let header = crate::npy_object::parse_header(bytes).map_err(|m| DatasetError::format(npz, format!("{name}: {m}")))?;
    if header.shape.len() != 2 || header.shape[1] != 2 {
        return Err(DatasetError::format(npz, format!("{name}: shape {:?}, expected (n, 2)", header.shape)));
    }
    match header.descr.as_str() {
        "<f8" => {
            let (_, d) = vpr_data::npy::from_bytes::<f64>(bytes).map_err(bad)?;
            Ok(Coords::Utm(d.chunks_exact(2).map(|c| [c[0], c[1]]).collect()))
        }
        "<i8" => {
            let (_, d) = vpr_data::npy::from_bytes::<i64>(bytes).map_err(bad)?;
            Ok(Coords::Frames(d.chunks_exact(2).map(|c| c[0]).collect()))
        }
        other => Err(DatasetError::format(npz, format!("{name}: dtype {other}, expected <f8 or <i8"))),
    }
}

/// The scalar `posDistThr` (stored as int64 or float64).
fn scalar(bytes: &[u8], npz: &Path) -> Result<f64> {
    let bad = |e: std::io::Error| DatasetError::format(npz, format!("posDistThr.npy: {e}"));
    match vpr_data::npy::from_bytes::<i64>(bytes) {
        Ok((_, v)) if v.len() == 1 => Ok(v[0] as f64),
        _ => {
            let (_, v) = vpr_data::npy::from_bytes::<f64>(bytes).map_err(bad)?;
            v.first().copied().ok_or_else(|| DatasetError::format(npz, "posDistThr.npy is empty"))
        }
    }
}

/// The `<prefix>_imageNames_{index,query}.txt` pair next to `npz`: the longest prefix of the
/// stem, cut at `_`, for which both exist.
pub fn name_lists(npz: &Path) -> Result<(PathBuf, PathBuf)> {
    let dir = npz.parent().unwrap_or(Path::new("."));
    let stem = npz.file_stem().and_then(|s| s.to_str()).unwrap_or("");
    let mut prefix = stem;
    loop {
        let (i, q) =
            (dir.join(format!("{prefix}_imageNames_index.txt")), dir.join(format!("{prefix}_imageNames_query.txt")));
        if i.is_file() && q.is_file() {
            return Ok((i, q));
        }
        match prefix.rsplit_once('_') {
            Some((p, _)) => prefix = p,
            None => {
                return Err(DatasetError::format(npz, "no matching <prefix>_imageNames_index.txt / _query.txt beside it"))
            }
        }
    }
}

fn read_lines(path: &Path) -> Result<Vec<String>> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    Ok(text.lines().map(|l| l.trim().trim_start_matches("./").to_string()).filter(|l| !l.is_empty()).collect())
}

/// Import one Patch-NetVLAD `.npz` with its name lists.
pub fn import(npz: &Path, opts: &PatchNetVladOptions) -> Result<Dataset> {
    let file = std::fs::File::open(npz).map_err(|e| DatasetError::io(npz, e))?;
    let mut zip =
        zip::ZipArchive::new(file).map_err(|e| DatasetError::format(npz, format!("not a zip/npz archive: {e}")))?;
    let db_c = coords(&member(&mut zip, npz, "utmDb.npy")?, npz, "utmDb.npy")?;
    let q_c = coords(&member(&mut zip, npz, "utmQ.npy")?, npz, "utmQ.npy")?;
    let thr = scalar(&member(&mut zip, npz, "posDistThr.npy")?, npz)?;
    let (idx_list, q_list) = name_lists(npz)?;
    let (db_names, q_names) = (read_lines(&idx_list)?, read_lines(&q_list)?);
    let stem = npz.file_stem().and_then(|s| s.to_str()).unwrap_or("").to_string();
    let zone = opts.zone.or_else(|| known_zone(&stem));
    let to_items = |c: Coords, names: Vec<String>, list: &Path| -> Result<Vec<Item>> {
        let positions: Vec<Position> = match c {
            Coords::Frames(f) => f.into_iter().map(Position::Frame).collect(),
            Coords::Utm(u) => {
                let z = zone.ok_or_else(|| {
                    DatasetError::format(npz, "UTM zone unknown for this dataset; give it (`--format patchnetvlad:17N`, PatchNetVladOptions::zone)")
                })?;
                u.into_iter()
                    .map(|[e, n]| Position::Utm { east: e, north: n, zone: z.number, north_hemisphere: z.north })
                    .collect()
            }
        };
        if positions.len() != names.len() {
            return Err(DatasetError::format(
                list,
                format!("{} names for {} coordinates in {}", names.len(), positions.len(), npz.display()),
            ));
        }
        Ok(names.into_iter().zip(positions).map(|(n, p)| Item::new(n).at(p)).collect())
    };
    Ok(Dataset {
        name: stem,
        db: to_items(db_c, db_names, &idx_list)?,
        queries: to_items(q_c, q_names, &q_list)?,
        positives: None,
        default_threshold: Some(thr),
        leave_one_out: false,
    })
}

/// UTM (east, north) encoded in a Tokyo 24/7 database path's folder name
/// (`03814/381418.231_3946450.428/<pano>_012_000.png`), a cross-check of `utmDb`.
pub fn tokyo_folder_utm(path: &str) -> Option<(f64, f64)> {
    let mut parts = path.rsplit('/');
    parts.next()?;
    let (e, n) = parts.next()?.split_once('_')?;
    Some((e.parse().ok()?, n.parse().ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::tests::data;

    fn gt(name: &str) -> PathBuf {
        data("ground-truth-only/PatchNetVLAD_gt").join(name)
    }

    #[test]
    fn pitts30k_test() {
        let ds = import(&gt("pitts30k_test.npz"), &PatchNetVladOptions::default()).unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (10_000, 6_816));
        assert_eq!(ds.default_threshold, Some(25.0));
        assert_eq!(ds.db[0].path, "Pittsburgh250k/000/000829_pitch1_yaw1.jpg");
        assert_eq!(ds.queries[0].path, "Pittsburgh250k/queries_real/000/000546_pitch1_yaw1.jpg");
        assert_eq!(
            ds.queries[0].position,
            Some(Position::Utm {
                east: 584_744.965_846_231_8,
                north: 4_476_709.918_294_312,
                zone: 17,
                north_hemisphere: true
            })
        );
    }

    #[test]
    fn tokyo247_names_agree_with_utm() {
        let ds = import(&gt("tokyo247.npz"), &PatchNetVladOptions::default()).unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (75_984, 315));
        let mut checked = 0;
        for it in &ds.db {
            let (e, n) = tokyo_folder_utm(&it.path).unwrap_or_else(|| panic!("{}", it.path));
            let Some(Position::Utm { east, north, zone: 54, .. }) = it.position else { panic!() };
            // Folder names have 3 decimals, utmDb was rounded to 2: agree to 5 mm.
            assert!((east - e).abs() <= 0.0051 && (north - n).abs() <= 0.0051, "{} vs {east},{north}", it.path);
            checked += 1;
        }
        assert_eq!(checked, 75_984);
    }

    #[test]
    fn nordland_frames_and_unknown_zone() {
        let ds = import(&gt("nordland.npz"), &PatchNetVladOptions::default()).unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (27_592, 27_592));
        assert_eq!(ds.default_threshold, Some(10.0));
        assert_eq!(ds.db[5].position, Some(Position::Frame(5)));
        assert_eq!(ds.queries[0].path, "nordland/winter/images-00202.png");
        // The same file under a name that reveals no zone is refused rather than guessed.
        assert!(known_zone("mapillarysf").is_none());
        let err = import(&gt("LICENSE_PatchNetVLAD.txt"), &PatchNetVladOptions::default()).unwrap_err().to_string();
        assert!(err.contains("LICENSE_PatchNetVLAD.txt") && err.contains("npz"), "{err}");
    }
}
