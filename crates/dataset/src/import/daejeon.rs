//! Daejeon520 (the SPVP paper's dataset; github.com/canhld94/Daejeon520).
//!
//! `database.csv` / `query.csv` list panoramas as headerless `PanoramaID,latitude,longitude`
//! rows. Each panorama was cut into 8 perspective images `PanoramaID_X`, X = 0..7 at yaw X*45°,
//! and those images are the database and query items (259,040 and 4,000). The images were never
//! published and their file extension is not documented, so item paths are
//! `database/PanoramaID_X` and `query/PanoramaID_X` exactly as the readme names them.
//!
//! `annotations/D.csv` (D = 10, 20, 25, 30, 40, 50 m) gives per query panorama the database
//! panoramas the author counts as correct; they become [`Positives::PerThreshold`], expanded to
//! all 8 images of each correct panorama for every image of the query panorama.

use std::collections::HashMap;
use std::path::Path;

use vpr_geo::Position;

use crate::dataset::{Dataset, Item, Positives, ThresholdPositives};
use crate::error::{DatasetError, Result};
use crate::import::read_csv;

/// Perspective images per panorama.
pub const VIEWS: usize = 8;

/// Import the Daejeon520 folder.
pub fn import(dir: &Path) -> Result<Dataset> {
    let db_p = panoramas(&dir.join("database.csv"))?;
    let q_p = panoramas(&dir.join("query.csv"))?;
    let db_index: HashMap<&str, usize> = db_p.iter().enumerate().map(|(i, p)| (p.0.as_str(), i)).collect();
    let q_index: HashMap<&str, usize> = q_p.iter().enumerate().map(|(i, p)| (p.0.as_str(), i)).collect();

    let mut sets = Vec::new();
    for (d, file) in annotation_files(&dir.join("annotations"))? {
        let (_, rows) = read_csv(&file, false)?;
        let mut per_pano: Vec<Vec<usize>> = vec![Vec::new(); q_p.len()];
        for r in &rows {
            let qi = *q_index.get(r.fields[0].as_str()).ok_or_else(|| {
                DatasetError::parse(&file, r.line, format!("query panorama '{}' is not in query.csv", r.fields[0]))
            })?;
            for id in r.fields[1..].iter().filter(|s| !s.is_empty()) {
                let di = *db_index.get(id.as_str()).ok_or_else(|| {
                    DatasetError::parse(&file, r.line, format!("panorama '{id}' is not in database.csv"))
                })?;
                per_pano[qi].push(di);
            }
            per_pano[qi].sort_unstable();
            per_pano[qi].dedup();
        }
        // Expand panoramas to images: query image (q, x) -> images (d, 0..8) of each positive d.
        let mut positives = Vec::with_capacity(q_p.len() * VIEWS);
        for pano in &per_pano {
            let imgs: Vec<usize> = pano.iter().flat_map(|&d| (0..VIEWS).map(move |x| d * VIEWS + x)).collect();
            positives.extend(std::iter::repeat_n(imgs, VIEWS));
        }
        sets.push(ThresholdPositives { threshold: d, positives });
    }
    Ok(Dataset {
        name: "daejeon520".into(),
        db: expand(&db_p, "database"),
        queries: expand(&q_p, "query"),
        positives: (!sets.is_empty()).then_some(Positives::PerThreshold(sets)),
        default_threshold: Some(25.0),
        leave_one_out: false,
    })
}

/// `(id, lat, lon)` rows of a panorama list.
fn panoramas(path: &Path) -> Result<Vec<(String, f64, f64)>> {
    let (_, rows) = read_csv(path, false)?;
    let mut seen = HashMap::new();
    rows.iter()
        .map(|r| {
            if r.fields.len() != 3 {
                return Err(DatasetError::parse(
                    path,
                    r.line,
                    format!("{} fields, expected PanoramaID,latitude,longitude", r.fields.len()),
                ));
            }
            let num = |i: usize, what: &str| {
                r.fields[i]
                    .parse::<f64>()
                    .map_err(|_| DatasetError::parse(path, r.line, format!("{what} '{}' is not a number", r.fields[i])))
            };
            let (lat, lon) = (num(1, "latitude")?, num(2, "longitude")?);
            Position::LatLon { lat, lon }.validate().map_err(|e| DatasetError::parse(path, r.line, e.to_string()))?;
            if let Some(prev) = seen.insert(r.fields[0].clone(), r.line) {
                return Err(DatasetError::parse(path, r.line, format!("panorama '{}' repeats line {prev}", r.fields[0])));
            }
            Ok((r.fields[0].clone(), lat, lon))
        })
        .collect()
}

/// `annotations/<D>.csv` files, sorted by D.
fn annotation_files(dir: &Path) -> Result<Vec<(f64, std::path::PathBuf)>> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let p = e.map_err(|e| DatasetError::io(dir, e))?.path();
        let d = p.extension().filter(|x| *x == "csv").and_then(|_| p.file_stem()?.to_str()?.parse::<f64>().ok());
        if let Some(d) = d {
            out.push((d, p));
        }
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    Ok(out)
}

fn expand(panos: &[(String, f64, f64)], folder: &str) -> Vec<Item> {
    panos
        .iter()
        .flat_map(|(id, lat, lon)| {
            (0..VIEWS).map(move |x| Item {
                path: format!("{folder}/{id}_{x}"),
                position: Some(Position::LatLon { lat: *lat, lon: *lon }),
                heading_deg: Some(x as f32 * 45.0),
                panorama_id: Some(id.clone()),
                same_as: Vec::new(),
                time: None,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::tests::data;

    #[test]
    fn imports_the_real_metadata() {
        let ds = import(&data("ground-truth-only/daejeon520")).unwrap();
        ds.validate().unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (259_040, 4_000));
        assert_eq!(ds.db[0].path, "database/_BNGH7i7eZVDuWaCtN-iZUA_0");
        assert_eq!(ds.db[7].heading_deg, Some(315.0));
        assert_eq!(ds.db[7].panorama_id.as_deref(), Some("_BNGH7i7eZVDuWaCtN-iZUA"));
        assert_eq!(ds.db[0].position, Some(Position::LatLon { lat: 36.325458, lon: 127.408969 }));
        // query.csv's first row carries a trailing space: "127.404574 ".
        assert_eq!(ds.queries[0].position, Some(Position::LatLon { lat: 36.325423, lon: 127.404574 }));
        let Some(Positives::PerThreshold(sets)) = &ds.positives else { panic!() };
        let ds_: Vec<f64> = sets.iter().map(|s| s.threshold).collect();
        assert_eq!(ds_, [10.0, 20.0, 25.0, 30.0, 40.0, 50.0]);
        // Panorama counts per threshold (from the files): 788 ... 10385; each is 8 x 8 image pairs.
        let pairs: Vec<usize> = sets.iter().map(|s| s.positives.iter().map(Vec::len).sum()).collect();
        assert_eq!(pairs, [788, 2349, 3269, 4372, 7116, 10385].map(|n| n * 64));
        // The first query panorama's 25 m list starts with _g20ksgjt26B7JKeEtxoKVg.
        let p25 = ds.positives.as_ref().unwrap().at(25.0).unwrap();
        assert!(p25[0].iter().any(|&i| ds.db[i].path == "database/_g20ksgjt26B7JKeEtxoKVg_3"));
        assert_eq!(p25[0], p25[7], "all 8 views of a query panorama share positives");
    }

    #[test]
    fn malformed_panorama_list_is_reported() {
        let d = std::env::temp_dir().join(format!("vpr-eval-daejeon-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("database.csv"), "a,36.3,127.4\nb,36.3\n").unwrap();
        std::fs::write(d.join("query.csv"), "q,36.3,127.4\n").unwrap();
        let err = import(&d).unwrap_err().to_string();
        assert!(err.contains("database.csv:2") && err.contains("2 fields"), "{err}");
        std::fs::write(d.join("database.csv"), "a,36.3,127.4\n").unwrap();
        std::fs::create_dir_all(d.join("annotations")).unwrap();
        std::fs::write(d.join("annotations/25.csv"), "q,a,zz\n").unwrap();
        let err = import(&d).unwrap_err().to_string();
        std::fs::remove_dir_all(&d).ok();
        assert!(err.contains("25.csv:1") && err.contains("'zz'"), "{err}");
    }
}
