//! Importers: turn the many on-disk layouts of VPR benchmarks into one [`Dataset`].
//!
//! Each submodule reads one layout; [`import`] picks one by looking at the folder (or file).

pub mod at_names;
pub mod correspondence;
pub mod daejeon;
pub mod msls;
pub mod netvlad_mat;
pub mod patchnetvlad;
pub mod position_csv;
pub mod sequence;
pub mod vprbench;

use std::path::Path;

use crate::dataset::Dataset;
use crate::error::{DatasetError, Result};

pub use netvlad_mat::NetVladMatOptions;
pub use patchnetvlad::PatchNetVladOptions;

/// The layouts [`import`] understands.
#[derive(Debug, Clone, PartialEq)]
pub enum Format {
    /// A JSON manifest written by [`Dataset::save_json`] (`manifest.json` in a folder, or the file).
    Manifest,
    /// Daejeon520: `database.csv`, `query.csv` (PanoramaID, lat, lon) and `annotations/D.csv`.
    Daejeon520,
    /// VPR-Bench: `ground_truth_new.npy` with `ref/` and `query/` folders.
    VprBench,
    /// `gt.csv` mapping each query (path or index) to its positive references.
    CorrespondenceCsv,
    /// `database.csv` and `queries.csv` (or `query.csv`) with a header naming a path column and
    /// lat/lon or UTM columns (optional heading, panorama, same_as, time); `database.csv` alone is
    /// a single-capture set evaluated leave-one-out.
    PositionCsv,
    /// NetVLAD: a `.mat` file with the struct `dbStruct` (dbImageFns, utmDb, qImageFns, utmQ,
    /// posDistThr), as Pittsburgh 250k/30k and Tokyo 24/7 ship their ground truth.
    NetVladMat(NetVladMatOptions),
    /// Patch-NetVLAD: `<name>.npz` (utmDb, utmQ, posDistThr) with `<prefix>_imageNames_*.txt`.
    PatchNetVlad(PatchNetVladOptions),
    /// `database/` and `queries/` folders whose file names follow the
    /// `@UTM_east@UTM_north@zone@band@lat@lon@...` convention.
    AtFilenames,
    /// Mapillary Street-level Sequences: a city's `database/raw.csv` and `query/raw.csv` (key,
    /// lon, lat, ca, captured_at, pano) with `images/<key>.jpg`, or a folder of such cities.
    Msls,
    /// `ref/` and `query/` folders of one traverse each; positions are frame numbers and a query
    /// matches references within `tolerance` frames.
    Sequence { tolerance: u32 },
}

/// Guess the layout of `path` from the files present.
pub fn detect(path: &Path) -> Result<Format> {
    if path.is_file() {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        return match ext.as_str() {
            "json" => Ok(Format::Manifest),
            "npz" => Ok(Format::PatchNetVlad(PatchNetVladOptions::default())),
            "npy" => Ok(Format::VprBench),
            "mat" => Ok(Format::NetVladMat(NetVladMatOptions::default())),
            _ => Err(DatasetError::format(path, "cannot tell the dataset format of this file")),
        };
    }
    if !path.is_dir() {
        return Err(DatasetError::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "no such dataset")));
    }
    let has = |name: &str| path.join(name).exists();
    if has("manifest.json") {
        return Ok(Format::Manifest);
    }
    if has("database.csv") && has("query.csv") && has("annotations") {
        return Ok(Format::Daejeon520);
    }
    if has("ground_truth_new.npy") && has("ref") && has("query") {
        return Ok(Format::VprBench);
    }
    if has("gt.csv") {
        return Ok(Format::CorrespondenceCsv);
    }
    if has("database.csv") {
        // With queries.csv / query.csv: database and queries; alone: a leave-one-out set.
        return Ok(Format::PositionCsv);
    }
    if msls::detect(path) {
        return Ok(Format::Msls);
    }
    if has("ref") && has("query") {
        return Ok(Format::Sequence { tolerance: 0 });
    }
    if has("database") && (has("queries") || has("query")) {
        return Ok(Format::AtFilenames);
    }
    let npz = files_with_ext(path, "npz")?;
    if npz.len() == 1 {
        return Ok(Format::PatchNetVlad(PatchNetVladOptions::default()));
    }
    if npz.len() > 1 {
        return Err(DatasetError::format(
            path,
            format!("holds several .npz ground truths ({}); import one of the files", npz.join(", ")),
        ));
    }
    Err(DatasetError::format(path, "no known dataset layout (see vpr_eval::import::Format)"))
}

/// Import a dataset folder (or a manifest / `.npz` / `.npy` file), detecting the layout unless
/// `format` is given. The result is validated.
pub fn import(path: &Path, format: Option<Format>) -> Result<Dataset> {
    let format = match format {
        Some(f) => f,
        None => detect(path)?,
    };
    let ds = match format {
        Format::Manifest => {
            let file = if path.is_dir() { path.join("manifest.json") } else { path.to_path_buf() };
            return Dataset::load_json(&file);
        }
        Format::Daejeon520 => daejeon::import(path)?,
        Format::VprBench => {
            let dir = if path.is_file() { path.parent().unwrap_or(Path::new(".")) } else { path };
            vprbench::import(dir)?
        }
        Format::CorrespondenceCsv => correspondence::import(path)?,
        Format::PositionCsv => position_csv::import(path)?,
        Format::PatchNetVlad(opts) => {
            let npz = if path.is_file() {
                path.to_path_buf()
            } else {
                let f = files_with_ext(path, "npz")?;
                match f.as_slice() {
                    [one] => path.join(one),
                    _ => return Err(DatasetError::format(path, "expected exactly one .npz file")),
                }
            };
            patchnetvlad::import(&npz, &opts)?
        }
        Format::AtFilenames => at_names::import(path)?,
        Format::Msls => msls::import(path)?,
        Format::NetVladMat(opts) => netvlad_mat::import(path, &opts)?,
        Format::Sequence { tolerance } => sequence::import(path, "ref", "query", tolerance)?,
    };
    ds.validate()?;
    Ok(ds)
}

/// Names (not paths) of the files in `dir` with extension `ext`, sorted.
fn files_with_ext(dir: &Path, ext: &str) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let e = e.map_err(|e| DatasetError::io(dir, e))?;
        let p = e.path();
        if p.is_file() && p.extension().and_then(|x| x.to_str()).is_some_and(|x| x.eq_ignore_ascii_case(ext)) {
            out.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    out.sort();
    Ok(out)
}

/// One CSV record with its 1-based line number.
pub(crate) struct Record {
    pub line: u64,
    pub fields: Vec<String>,
}

/// Read a CSV file (fields trimmed, rows may differ in length). With `header`, the first row is
/// returned separately. Errors name the file and line.
pub(crate) fn read_csv(path: &Path, header: bool) -> Result<(Option<Vec<String>>, Vec<Record>)> {
    let file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let mut r = csv::ReaderBuilder::new().has_headers(header).flexible(true).trim(csv::Trim::All).from_reader(file);
    let csv_err = |e: csv::Error| {
        let line = e.position().map_or(0, |p| p.line());
        DatasetError::parse(path, line, format!("malformed CSV: {e}"))
    };
    let head =
        if header { Some(r.headers().map_err(csv_err)?.iter().map(str::to_string).collect::<Vec<_>>()) } else { None };
    let mut rows = Vec::new();
    for rec in r.records() {
        let rec = rec.map_err(csv_err)?;
        let line = rec.position().map_or(0, |p| p.line());
        let fields: Vec<String> = rec.iter().map(str::to_string).collect();
        if fields.iter().all(|f| f.is_empty()) {
            continue;
        }
        rows.push(Record { line, fields });
    }
    Ok((head, rows))
}

const IMAGE_EXTS: &[&str] = &["jpg", "jpeg", "png", "webp", "bmp", "tif", "tiff"];

/// Image files under `root/sub` (recursively if asked), as `/`-separated paths relative to
/// `root`, in natural order (so `db10` follows `db9` and frame numbers stay in sequence).
pub(crate) fn list_images(root: &Path, sub: &str, recursive: bool) -> Result<Vec<String>> {
    fn walk(root: &Path, dir: &Path, recursive: bool, out: &mut Vec<String>) -> Result<()> {
        for e in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
            let p = e.map_err(|e| DatasetError::io(dir, e))?.path();
            if p.is_dir() {
                if recursive {
                    walk(root, &p, recursive, out)?;
                }
            } else if p
                .extension()
                .and_then(|x| x.to_str())
                .is_some_and(|x| IMAGE_EXTS.iter().any(|i| x.eq_ignore_ascii_case(i)))
            {
                let rel = p.strip_prefix(root).unwrap_or(&p);
                out.push(rel.to_string_lossy().replace('\\', "/"));
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(root, &root.join(sub), recursive, &mut out)?;
    out.sort_by(|a, b| natural_cmp(a, b));
    Ok(out)
}

/// Compare strings treating runs of digits as numbers.
pub(crate) fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    fn runs(s: &str) -> Vec<(bool, &str)> {
        let mut v = Vec::new();
        let mut start = 0;
        let bytes = s.as_bytes();
        for i in 1..=bytes.len() {
            if i == bytes.len() || bytes[i].is_ascii_digit() != bytes[start].is_ascii_digit() {
                v.push((bytes[start].is_ascii_digit(), &s[start..i]));
                start = i;
            }
        }
        v
    }
    let (ra, rb) = (runs(a), runs(b));
    for (x, y) in ra.iter().zip(&rb) {
        let o = match (x.0, y.0) {
            (true, true) => {
                let (tx, ty) = (x.1.trim_start_matches('0'), y.1.trim_start_matches('0'));
                tx.len().cmp(&ty.len()).then_with(|| tx.cmp(ty)).then_with(|| x.1.len().cmp(&y.1.len()))
            }
            _ => x.1.cmp(y.1),
        };
        if o.is_ne() {
            return o;
        }
    }
    ra.len().cmp(&rb.len())
}

/// The number at the end of a file stem (`images-00010.png` -> 10, `0000003.jpg` -> 3).
pub(crate) fn trailing_number(path: &str) -> Option<i64> {
    let name = path.rsplit('/').next()?;
    let stem = name.rsplit_once('.').map_or(name, |(s, _)| s);
    let digits: String = stem.chars().rev().take_while(|c| c.is_ascii_digit()).collect();
    if digits.is_empty() || digits.len() > 18 {
        return None;
    }
    digits.chars().rev().collect::<String>().parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    pub(crate) fn data(rel: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data").join(rel)
    }

    #[test]
    fn natural_order_and_frame_numbers() {
        let mut v = vec!["db10.jpg", "db9.jpg", "db1.jpg", "db01.jpg"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, ["db1.jpg", "db01.jpg", "db9.jpg", "db10.jpg"]);
        assert_eq!(trailing_number("winter/images-00010.png"), Some(10));
        assert_eq!(trailing_number("query/0000003.jpg"), Some(3));
        assert_eq!(trailing_number("q/a.jpg"), None);
    }

    #[test]
    fn detects_every_real_layout() {
        assert_eq!(detect(&data("ground-truth-only/daejeon520")).unwrap(), Format::Daejeon520);
        assert_eq!(detect(&data("corridor")).unwrap(), Format::VprBench);
        assert_eq!(detect(&data("gardens-point-mini")).unwrap(), Format::CorrespondenceCsv);
        assert_eq!(detect(&data("nordland-thumbs")).unwrap(), Format::CorrespondenceCsv);
        assert!(matches!(
            detect(&data("ground-truth-only/PatchNetVLAD_gt/pitts30k_test.npz")).unwrap(),
            Format::PatchNetVlad(_)
        ));
        let err = detect(&data("ground-truth-only/PatchNetVLAD_gt")).unwrap_err().to_string();
        assert!(err.contains("several .npz"), "{err}");
        assert!(detect(&data("imagenet-sanity")).is_err());
        assert!(detect(&data("does-not-exist")).is_err());
    }
}
