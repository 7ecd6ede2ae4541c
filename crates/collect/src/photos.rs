//! Phone photos as a database: each photo placed where its EXIF GPS says it was taken.
//!
//! The output is the same `database.csv` every other dataset uses (`path, lat, lon, heading,
//! altitude, time`), so `vpr index build --dataset DIR` and `vpr eval --dataset DIR` read it as it
//! is. Photos are referenced where they lie (paths relative to the output folder when they are
//! inside it, absolute otherwise) or copied into `DIR/images` with `copy`. Orientation is not
//! rewritten: every reader in vpr applies the EXIF orientation when it decodes a photo.
//! Photos without a GPS fix, and files that cannot be read, are listed with the reason and
//! skipped; nothing is written unless at least one photo has a position.

use std::path::{Path, PathBuf};

use crate::exif;

/// One placed photo.
#[derive(Debug, Clone, PartialEq)]
pub struct PlacedPhoto {
    /// As written to `database.csv`.
    pub path: String,
    pub source: PathBuf,
    pub lat: f64,
    pub lon: f64,
    pub heading_deg: Option<f64>,
    pub altitude_m: Option<f64>,
    pub time: Option<String>,
}

/// The outcome of an import.
#[derive(Debug, Default)]
pub struct PhotoImport {
    pub placed: Vec<PlacedPhoto>,
    /// Photos left out, with why.
    pub skipped: Vec<(PathBuf, String)>,
    /// Headings that were relative to magnetic north (kept as written; the note says so).
    pub magnetic_headings: usize,
    pub csv: PathBuf,
}

/// Reads the EXIF GPS of `photos` and writes `out/database.csv` (atomically). With `copy`, the
/// photos are copied into `out/images/` first (same file names; a name taken twice is an error).
pub fn import(photos: &[PathBuf], out: &Path, copy: bool) -> Result<PhotoImport, String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: cannot create: {e}", out.display()))?;
    let out_abs = out.canonicalize().map_err(|e| format!("{}: {e}", out.display()))?;
    let mut res = PhotoImport { csv: out.join("database.csv"), ..Default::default() };
    let mut names = std::collections::HashSet::new();
    for p in photos {
        let g = match exif::read_file(p) {
            Ok(Some(g)) => g,
            Ok(None) => {
                res.skipped.push((p.clone(), "no EXIF block (no GPS position)".into()));
                continue;
            }
            Err(e) => {
                res.skipped.push((p.clone(), e));
                continue;
            }
        };
        let Some((lat, lon)) = g.position() else {
            res.skipped.push((p.clone(), "EXIF has no GPS position".into()));
            continue;
        };
        if g.heading_deg.is_some() && g.heading_magnetic {
            res.magnetic_headings += 1;
        }
        let path = if copy {
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if !names.insert(name.clone()) {
                return Err(format!("{}: another photo is already named {name}; copying needs distinct file names", p.display()));
            }
            let dst = out.join("images").join(&name);
            std::fs::create_dir_all(out.join("images")).map_err(|e| format!("{}: {e}", out.join("images").display()))?;
            let bytes = std::fs::read(p).map_err(|e| format!("{}: cannot read: {e}", p.display()))?;
            vpr_data::atomic::write_atomic(&dst, &bytes).map_err(|e| format!("{}: cannot write: {e}", dst.display()))?;
            format!("images/{name}")
        } else {
            let abs = p.canonicalize().map_err(|e| format!("{}: {e}", p.display()))?;
            match abs.strip_prefix(&out_abs) {
                Ok(rel) => rel.to_string_lossy().into_owned(),
                Err(_) => abs.to_string_lossy().into_owned(),
            }
        };
        res.placed.push(PlacedPhoto {
            path,
            source: p.clone(),
            lat,
            lon,
            heading_deg: g.heading_deg,
            altitude_m: g.altitude_m,
            time: g.time,
        });
    }
    if res.placed.is_empty() {
        return Err(format!("none of the {} photos carries an EXIF GPS position; nothing written", photos.len()));
    }
    let mut w = csv::Writer::from_writer(Vec::new());
    let opt = |v: Option<f64>| v.map(|x| format!("{x:.2}")).unwrap_or_default();
    w.write_record(["path", "lat", "lon", "heading", "altitude", "time"]).map_err(|e| e.to_string())?;
    for r in &res.placed {
        w.write_record([
            r.path.clone(),
            format!("{:.7}", r.lat),
            format!("{:.7}", r.lon),
            opt(r.heading_deg),
            opt(r.altitude_m),
            r.time.clone().unwrap_or_default(),
        ])
        .map_err(|e| e.to_string())?;
    }
    let bytes = w.into_inner().map_err(|e| e.to_string())?;
    vpr_data::atomic::write_atomic(&res.csv, &bytes).map_err(|e| format!("{}: cannot write: {e}", res.csv.display()))?;
    Ok(res)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lund() -> Vec<PathBuf> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/lund-exif");
        let mut v: Vec<PathBuf> =
            std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|e| e == "jpg")).collect();
        v.sort();
        v
    }

    #[test]
    fn lund_photos_become_a_database_and_a_photo_without_gps_is_listed() {
        let t = tempfile::tempdir().unwrap();
        let mut photos = lund();
        // A photo without EXIF (PNG) and a text file named .jpg.
        let png = t.path().join("plain.png");
        image::RgbImage::new(4, 4).save(&png).unwrap();
        let junk = t.path().join("junk.jpg");
        std::fs::write(&junk, b"not a photo").unwrap();
        photos.push(png.clone());
        photos.push(junk.clone());
        let out = t.path().join("db");
        let r = import(&photos, &out, true).unwrap();
        assert_eq!(r.placed.len(), 29);
        assert_eq!(r.skipped.len(), 2);
        assert!(r.skipped.iter().any(|(p, why)| p == &png && why.contains("no EXIF")), "{:?}", r.skipped);
        assert!(r.skipped.iter().any(|(p, _)| p == &junk));
        // The manifest has the header the dataset importer reads.
        let ds = read_manifest(&out);
        assert_eq!(ds.len(), 29);
        assert!(out.join("images/01.jpg").exists());
        // Photos taken along one street, a few metres apart: consecutive ones within 50 m.
        for w in r.placed.windows(2) {
            let d = vpr_geo::haversine(w[0].lat, w[0].lon, w[1].lat, w[1].lon);
            assert!(d < 50.0, "{} -> {}: {d} m", w[0].path, w[1].path);
        }
    }

    /// Reads the CSV back with a plain CSV reader (the CLI test indexes the same file through
    /// the dataset importer).
    fn read_manifest(dir: &Path) -> Vec<csv::StringRecord> {
        let mut r = csv::Reader::from_path(dir.join("database.csv")).unwrap();
        assert_eq!(r.headers().unwrap().iter().collect::<Vec<_>>(), ["path", "lat", "lon", "heading", "altitude", "time"]);
        r.records().map(|x| x.unwrap()).collect()
    }

    #[test]
    fn nothing_is_written_without_a_single_position() {
        let t = tempfile::tempdir().unwrap();
        let png = t.path().join("plain.png");
        image::RgbImage::new(4, 4).save(&png).unwrap();
        let e = import(&[png], &t.path().join("db"), false).unwrap_err();
        assert!(e.contains("nothing written"), "{e}");
        assert!(!t.path().join("db/database.csv").exists());
    }
}
