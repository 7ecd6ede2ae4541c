//! Mapillary Street-level Sequences (MSLS): per city, `database/` and `query/` folders, each
//! with `raw.csv` (an unnamed index column, then `key, lon, lat, ca, captured_at, pano`) and the
//! images at `images/<key>.jpg`. A folder of cities (MSLS's `train_val/`) imports them all, each
//! city's paths under its own name; positions are far enough apart that cities never match.
//!
//! As MSLS's own evaluation does, panoramas (`pano` true) are left out, and the dataset's
//! positive distance is 25 m. `ca` (compass angle, degrees clockwise from north) becomes the
//! heading, `captured_at` (milliseconds since 1970) the time. The `test/` cities carry no
//! positions (no `raw.csv`) and are refused with that reason.

use std::path::Path;

use vpr_geo::Position;

use crate::dataset::{Dataset, Item};
use crate::error::{DatasetError, Result};
use crate::import::{natural_cmp, read_csv};

/// MSLS's evaluation threshold: a database image within 25 m of the query is a positive.
pub const POSITIVE_M: f64 = 25.0;

/// Whether `dir` is one MSLS city (`database/raw.csv` and `query/raw.csv`).
pub fn is_city(dir: &Path) -> bool {
    dir.join("database").join("raw.csv").is_file() && dir.join("query").join("raw.csv").is_file()
}

/// The MSLS cities directly under `dir`, by name.
fn cities_under(dir: &Path) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let e = e.map_err(|e| DatasetError::io(dir, e))?;
        if e.path().is_dir() && is_city(&e.path()) {
            out.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    out.sort_by(|a, b| natural_cmp(a, b));
    Ok(out)
}

/// Whether `dir` is an MSLS city or a folder of them.
pub fn detect(dir: &Path) -> bool {
    is_city(dir) || cities_under(dir).is_ok_and(|c| !c.is_empty())
}

/// Import one city folder, or every city in a folder of them.
pub fn import(dir: &Path) -> Result<Dataset> {
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let cities: Vec<String> = if is_city(dir) { vec![String::new()] } else { cities_under(dir)? };
    if cities.is_empty() {
        let why = if dir.join("database").join("subtask_index.csv").is_file() {
            "an MSLS test city: it has no raw.csv, so no positions to evaluate against"
        } else {
            "no MSLS city here (a folder with database/raw.csv and query/raw.csv, or a folder of such cities)"
        };
        return Err(DatasetError::format(dir, why));
    }
    let (mut db, mut queries) = (Vec::new(), Vec::new());
    for city in &cities {
        db.extend(read_side(dir, city, "database")?);
        queries.extend(read_side(dir, city, "query")?);
    }
    Ok(Dataset { name, db, queries, positives: None, default_threshold: Some(POSITIVE_M), leave_one_out: false })
}

/// The non-panorama images of one city's `database` or `query` side, paths relative to `root`.
fn read_side(root: &Path, city: &str, side: &str) -> Result<Vec<Item>> {
    let prefix = if city.is_empty() { side.to_string() } else { format!("{city}/{side}") };
    let file = root.join(&prefix).join("raw.csv");
    let (head, rows) = read_csv(&file, true)?;
    let head: Vec<String> = head.unwrap_or_default().iter().map(|h| h.to_ascii_lowercase()).collect();
    let col = |name: &str| head.iter().position(|h| h == name);
    let need = |name: &str| {
        col(name).ok_or_else(|| DatasetError::parse(&file, 1, format!("no '{name}' column in header {head:?} (MSLS raw.csv has key, lon, lat, ca, captured_at, pano)")))
    };
    let (key_c, lon_c, lat_c) = (need("key")?, need("lon")?, need("lat")?);
    let (ca_c, time_c, pano_c) = (col("ca"), col("captured_at"), col("pano"));
    let mut items = Vec::with_capacity(rows.len());
    for r in &rows {
        let field = |c: usize| r.fields.get(c).map(String::as_str).unwrap_or("");
        let num = |c: usize| -> Result<f64> {
            let s = field(c);
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| DatasetError::parse(&file, r.line, format!("{} '{s}' is not a number", head[c])))
        };
        if let Some(c) = pano_c {
            let is_pano = match field(c).to_ascii_lowercase().as_str() {
                "true" | "1" => true,
                "false" | "0" | "" => false,
                other => return Err(DatasetError::parse(&file, r.line, format!("pano '{other}' is not True or False"))),
            };
            if is_pano {
                continue;
            }
        }
        let key = field(key_c);
        if key.is_empty() || key.contains(['/', '\\']) {
            return Err(DatasetError::parse(&file, r.line, format!("key '{key}' is not an image key")));
        }
        let position = Position::LatLon { lat: num(lat_c)?, lon: num(lon_c)? };
        position.validate().map_err(|e| DatasetError::parse(&file, r.line, e.to_string()))?;
        let heading_deg = match ca_c.filter(|&c| !field(c).is_empty()) {
            Some(c) => Some(num(c)?.rem_euclid(360.0) as f32),
            None => None,
        };
        let time = time_c.map(field).filter(|s| !s.is_empty()).map(str::to_string);
        let mut item = Item::new(format!("{prefix}/images/{key}.jpg"));
        item.position = Some(position);
        item.heading_deg = heading_deg;
        item.time = time;
        items.push(item);
    }
    Ok(items)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes an MSLS-shaped city from the published raw.csv format.
    fn city(root: &Path, name: &str, db: &str, q: &str) {
        for (side, body) in [("database", db), ("query", q)] {
            let d = root.join(name).join(side);
            std::fs::create_dir_all(d.join("images")).unwrap();
            std::fs::write(d.join("raw.csv"), format!(",key,lon,lat,ca,captured_at,pano\n{body}")).unwrap();
        }
    }

    #[test]
    fn imports_a_city_and_a_folder_of_cities() {
        let t = tempfile::tempdir().unwrap();
        let root = t.path().join("train_val");
        city(
            &root,
            "cph",
            "0,dbKeyA,12.5683,55.6761,90.5,1442394587000,False\n1,dbPano,12.5684,55.6762,10.0,1442394588000,True\n2,dbKeyB,12.5690,55.6765,-90,1442394589000,False\n",
            "0,qKeyA,12.56832,55.67611,92.0,1531234567000,False\n",
        );
        city(&root, "sf", "0,sfDb,-122.4194,37.7749,180,1500000000000,False\n", "0,sfQ,-122.41941,37.77491,181,1600000000000,False\n");

        // One city.
        let one = import(&root.join("cph")).unwrap();
        assert!(detect(&root.join("cph")));
        assert_eq!(one.db.iter().map(|i| i.path.as_str()).collect::<Vec<_>>(), ["database/images/dbKeyA.jpg", "database/images/dbKeyB.jpg"], "the panorama is left out");
        assert_eq!(one.queries[0].path, "query/images/qKeyA.jpg");
        assert_eq!(one.db[0].position, Some(Position::LatLon { lat: 55.6761, lon: 12.5683 }));
        assert_eq!(one.db[0].heading_deg, Some(90.5));
        assert_eq!(one.db[1].heading_deg, Some(270.0), "compass angles are taken modulo 360");
        assert_eq!(one.queries[0].time.as_deref(), Some("1531234567000"));
        assert_eq!(one.default_threshold, Some(POSITIVE_M));
        assert!(!one.leave_one_out);
        one.validate().unwrap();

        // train_val: every city, paths under the city's name.
        assert!(detect(&root));
        let all = crate::import::import(&root, None).unwrap();
        assert_eq!(all.db.len(), 3);
        assert_eq!(all.queries.iter().map(|i| i.path.as_str()).collect::<Vec<_>>(), ["cph/query/images/qKeyA.jpg", "sf/query/images/sfQ.jpg"]);
        assert_eq!(crate::import::detect(&root).unwrap(), crate::import::Format::Msls);
        assert_eq!(crate::import::detect(&root.join("sf")).unwrap(), crate::import::Format::Msls);
    }

    #[test]
    fn bad_rows_name_the_file_and_line() {
        let t = tempfile::tempdir().unwrap();
        city(t.path(), "x", "0,a,12.0,55.0,0,1,False\n1,b,12.0,north,0,1,False\n", "0,q,12.0,55.0,0,1,False\n");
        let e = import(&t.path().join("x")).unwrap_err().to_string();
        assert!(e.contains("database/raw.csv:3:") && e.contains("lat 'north' is not a number"), "{e}");

        city(t.path(), "y", "0,a,12.0,55.0,0,1,maybe\n", "0,q,12.0,55.0,0,1,False\n");
        let e = import(&t.path().join("y")).unwrap_err().to_string();
        assert!(e.contains("pano 'maybe'"), "{e}");

        city(t.path(), "z", "0,a,12.0,95.0,0,1,False\n", "0,q,12.0,55.0,0,1,False\n");
        assert!(import(&t.path().join("z")).is_err(), "latitude 95 is refused");

        // A test city: subtask_index.csv but no raw.csv.
        let test_city = t.path().join("test_city");
        std::fs::create_dir_all(test_city.join("database")).unwrap();
        std::fs::write(test_city.join("database").join("subtask_index.csv"), ",all\n0,True\n").unwrap();
        let e = import(&test_city).unwrap_err().to_string();
        assert!(e.contains("no raw.csv"), "{e}");
    }
}
