//! Item lists as CSV with a header: a path column plus lat/lon or UTM columns, and optionally
//! yaw, panorama id and time. Column names are matched case-insensitively against common
//! spellings so that files exported by other tools load without renaming.
//!
//! A UTM zone written with a letter (`17T`) is read as zone + latitude band (MGRS style), so `S`
//! there is band S (northern hemisphere); a separate `hemisphere` column takes `N`/`S`.

use std::path::Path;

use vpr_geo::{band_is_north, Position};

use crate::dataset::{Dataset, Item};
use crate::error::{DatasetError, Result};
use crate::import::read_csv;

const PATH: &[&str] = &["path", "file", "filename", "file_name", "image", "image_path", "name"];
const LAT: &[&str] = &["lat", "latitude"];
const LON: &[&str] = &["lon", "lng", "long", "longitude"];
const EAST: &[&str] = &["east", "easting", "utm_east", "utm_easting", "utm_e"];
const NORTH: &[&str] = &["north", "northing", "utm_north", "utm_northing", "utm_n"];
const ZONE: &[&str] = &["zone", "utm_zone", "utm_zone_number"];
const HEMI: &[&str] = &["hemisphere", "hemi"];
const BAND: &[&str] = &["band", "utm_band", "utm_zone_letter", "zone_letter"];
const YAW: &[&str] = &["yaw", "heading_deg", "heading", "bearing"];
const PANO: &[&str] = &["panorama", "panorama_id", "pano_id", "panoid"];
const TIME: &[&str] = &["time", "timestamp", "date", "datetime"];
const SAME_AS: &[&str] = &["same_as", "same", "duplicate_of"];

/// Import `database.csv` and `queries.csv` (or `query.csv`) from `dir`. A folder with only a
/// `database.csv` is a single-capture set: it is evaluated leave-one-out (every image a query
/// against the others, see [`crate::protocol`]).
pub fn import(dir: &Path) -> Result<Dataset> {
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let db = read_items(&dir.join("database.csv"))?;
    let q = ["queries.csv", "query.csv"].into_iter().map(|q| dir.join(q)).find(|p| p.exists());
    let Some(q) = q else {
        return Ok(Dataset { name, queries: db.clone(), db, positives: None, default_threshold: None, leave_one_out: true });
    };
    Ok(Dataset { name, db, queries: read_items(&q)?, positives: None, default_threshold: None, leave_one_out: false })
}

/// Read one item list.
pub fn read_items(path: &Path) -> Result<Vec<Item>> {
    let (head, rows) = read_csv(path, true)?;
    let head: Vec<String> = head.unwrap_or_default().iter().map(|h| h.to_ascii_lowercase()).collect();
    let col = |names: &[&str]| head.iter().position(|h| names.contains(&h.as_str()));
    let path_c = col(PATH).ok_or_else(|| {
        DatasetError::parse(path, 1, format!("no path column (one of {}) in header {head:?}", PATH.join(", ")))
    })?;
    let (lat_c, lon_c) = (col(LAT), col(LON));
    let (east_c, north_c, zone_c) = (col(EAST), col(NORTH), col(ZONE));
    let geo = match (lat_c, lon_c, east_c, north_c, zone_c) {
        (_, _, Some(e), Some(n), Some(z)) => Geo::Utm(e, n, z, col(HEMI), col(BAND), lat_c),
        (Some(la), Some(lo), ..) => Geo::LatLon(la, lo),
        (None, None, None, None, None) => Geo::None,
        _ => {
            return Err(DatasetError::parse(
                path,
                1,
                "position columns incomplete: need lat+lon or east+north+zone".to_string(),
            ))
        }
    };
    let (yaw_c, pano_c, time_c, same_c) = (col(YAW), col(PANO), col(TIME), col(SAME_AS));
    rows.iter()
        .map(|r| {
            let get = |c: usize| -> Result<&str> {
                r.fields.get(c).map(String::as_str).ok_or_else(|| {
                    DatasetError::parse(path, r.line, format!("{} fields, column '{}' missing", r.fields.len(), head[c]))
                })
            };
            let num = |c: usize| -> Result<f64> {
                let s = get(c)?;
                s.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| DatasetError::parse(path, r.line, format!("{} '{s}' is not a number", head[c])))
            };
            let opt = |c: Option<usize>| c.and_then(|c| r.fields.get(c)).filter(|s| !s.is_empty()).cloned();
            let p = get(path_c)?;
            if p.is_empty() {
                return Err(DatasetError::parse(path, r.line, "empty path"));
            }
            let position = match geo {
                Geo::None => None,
                Geo::LatLon(la, lo) => Some(Position::LatLon { lat: num(la)?, lon: num(lo)? }),
                Geo::Utm(e, n, z, hemi, band, lat) => {
                    let zs = get(z)?;
                    let digits: String = zs.chars().take_while(|c| c.is_ascii_digit()).collect();
                    let letter = zs[digits.len()..].trim().chars().next();
                    let zone: u8 = digits
                        .parse()
                        .ok()
                        .filter(|z| (1..=60).contains(z))
                        .ok_or_else(|| DatasetError::parse(path, r.line, format!("UTM zone '{zs}' is not 1..60")))?;
                    let north = if let Some(h) = opt(hemi) {
                        match h.to_ascii_lowercase().as_str() {
                            "n" | "north" => true,
                            "s" | "south" => false,
                            _ => return Err(DatasetError::parse(path, r.line, format!("hemisphere '{h}' is not N or S"))),
                        }
                    } else if let Some(b) = opt(band).and_then(|b| b.chars().next()).or(letter) {
                        band_is_north(b).ok_or_else(|| {
                            DatasetError::parse(path, r.line, format!("'{b}' is not a UTM latitude band"))
                        })?
                    } else if let Some(l) = lat {
                        num(l)? >= 0.0
                    } else {
                        return Err(DatasetError::parse(path, r.line, "UTM row without hemisphere, band or latitude"));
                    };
                    Some(Position::Utm { east: num(e)?, north: num(n)?, zone, north_hemisphere: north })
                }
            };
            if let Some(pos) = &position {
                pos.validate().map_err(|e| DatasetError::parse(path, r.line, e.to_string()))?;
            }
            let heading_deg = match yaw_c.and_then(|c| r.fields.get(c)).filter(|s| !s.is_empty()) {
                Some(_) => Some(num(yaw_c.unwrap())? as f32),
                None => None,
            };
            // `same_as` lists panorama ids separated by spaces (or ';').
            let same_as = opt(same_c)
                .map(|v| v.split(|c: char| c.is_whitespace() || c == ';').filter(|t| !t.is_empty()).map(str::to_string).collect())
                .unwrap_or_default();
            Ok(Item { path: p.to_string(), position, heading_deg, panorama_id: opt(pano_c), same_as, time: opt(time_c) })
        })
        .collect()
}

#[derive(Clone, Copy)]
enum Geo {
    None,
    LatLon(usize, usize),
    /// east, north, zone, hemisphere, band, latitude (for the hemisphere only)
    Utm(usize, usize, usize, Option<usize>, Option<usize>, Option<usize>),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp_dir(tag: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("vpr-eval-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn reads_latlon_and_utm_lists() {
        let d = tmp_dir("poscsv");
        std::fs::write(
            d.join("database.csv"),
            "Path,Latitude,Longitude,Heading,pano_id\ndb/0.jpg,36.3254,127.4089,90,p0\ndb/1.jpg, 36.3255 ,127.4090,,\n",
        )
        .unwrap();
        std::fs::write(
            d.join("queries.csv"),
            "file,utm_east,utm_north,utm_zone,timestamp\nq/0.jpg,584744.97,4476709.92,17T,2008-06\nq/1.jpg,334786,6252080,56H,\n",
        )
        .unwrap();
        let ds = crate::import::import(&d, None).unwrap();
        std::fs::remove_dir_all(&d).ok();
        assert_eq!(ds.db[0].position, Some(Position::LatLon { lat: 36.3254, lon: 127.4089 }));
        assert_eq!(ds.db[0].heading_deg, Some(90.0));
        assert_eq!(ds.db[0].panorama_id.as_deref(), Some("p0"));
        assert_eq!(ds.db[1].heading_deg, None);
        assert_eq!(
            ds.queries[0].position,
            Some(Position::Utm { east: 584744.97, north: 4476709.92, zone: 17, north_hemisphere: true })
        );
        assert_eq!(ds.queries[0].time.as_deref(), Some("2008-06"));
        assert!(matches!(ds.queries[1].position, Some(Position::Utm { zone: 56, north_hemisphere: false, .. })));
    }

    /// A folder with only `database.csv` (path, lat, lon, heading, panorama, same_as — the layout
    /// of the Street View development set) is a leave-one-out set.
    #[test]
    fn database_only_is_leave_one_out() {
        let d = tmp_dir("loocsv");
        std::fs::write(
            d.join("database.csv"),
            "path,lat,lon,heading,panorama,same_as\nimages/0_0.jpg,52.2,0.12,0,0,\nimages/0_1.jpg,52.2,0.12,90,0,\nimages/1_0.jpg,52.20005,0.12,0,1,0 7\n",
        )
        .unwrap();
        assert_eq!(crate::import::detect(&d).unwrap(), crate::import::Format::PositionCsv);
        let ds = crate::import::import(&d, None).unwrap();
        std::fs::remove_dir_all(&d).ok();
        assert!(ds.leave_one_out);
        assert_eq!(ds.queries, ds.db);
        assert_eq!(ds.db[2].same_as, vec!["0".to_string(), "7".to_string()]);
        assert_eq!(ds.db[1].panorama_id.as_deref(), Some("0"));
        assert_eq!(crate::protocol::exclusions(&ds)[2], vec![0, 1, 2]);
    }

    /// A malformed CSV fails with the file name, the line and what is wrong; never a panic.
    #[test]
    fn malformed_csv_reports_file_and_line() {
        let d = tmp_dir("badcsv");
        let f = d.join("database.csv");
        std::fs::write(&f, "path,lat,lon\na.jpg,36.1,127.2\nb.jpg,north,127.2\n").unwrap();
        let err = read_items(&f).unwrap_err().to_string();
        assert!(err.contains("database.csv:3") && err.contains("lat 'north' is not a number"), "{err}");

        std::fs::write(&f, "path,lat,lon\na.jpg,36.1\n").unwrap();
        let err = read_items(&f).unwrap_err().to_string();
        assert!(err.contains("database.csv:2") && err.contains("column 'lon' missing"), "{err}");

        std::fs::write(&f, "path,lat,lon\na.jpg,95,127\n").unwrap();
        assert!(read_items(&f).unwrap_err().to_string().contains("database.csv:2"));

        std::fs::write(&f, "image,lat\na.jpg,1\n").unwrap();
        assert!(read_items(&f).unwrap_err().to_string().contains("incomplete"));

        std::fs::write(&f, b"path,lat,lon\na.jpg,\xff,2\n").unwrap();
        assert!(read_items(&f).unwrap_err().to_string().contains("database.csv"), "invalid UTF-8");

        std::fs::write(&f, "lat,lon\n1,2\n").unwrap();
        assert!(read_items(&f).unwrap_err().to_string().contains("no path column"));

        std::fs::write(&f, b"path,lat,lon\n\"a.jpg,1,2\n").unwrap();
        let e = read_items(&f);
        std::fs::remove_dir_all(&d).ok();
        assert!(e.unwrap_err().to_string().contains("database.csv:2"), "unterminated quote");
    }
}
