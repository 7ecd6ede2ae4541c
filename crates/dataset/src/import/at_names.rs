//! The `@`-separated file-name convention of gmberton's VPR-datasets-downloader (used for
//! SF-XL, Pitts30k/250k, Tokyo 24/7, St Lucia, ... in that tooling):
//! `@UTM_east@UTM_north@UTM_zone_number@UTM_zone_letter@lat@lon@pano_id@tile_num@heading@pitch@roll@height@timestamp@note@.jpg`
//! Any field may be empty. The position comes from UTM when the zone is present (UTM is what
//! those datasets' 25 m criterion uses), else from lat/lon.

use std::path::Path;

use vpr_geo::{band_is_north, Position};

use crate::dataset::{Dataset, Item};
use crate::error::{DatasetError, Result};

/// Parse one path whose file name follows the convention. `Err` says which field is wrong;
/// `Ok(None)` means the name does not use the convention at all.
pub fn parse_name(path: &str) -> std::result::Result<Option<Item>, String> {
    let name = path.rsplit('/').next().unwrap_or(path);
    if !name.starts_with('@') {
        return Ok(None);
    }
    let f: Vec<&str> = name.split('@').collect();
    if f.len() < 7 {
        return Err(format!("'{name}' has {} '@' fields, expected at least 6", f.len() - 1));
    }
    let num = |i: usize, what: &str| -> std::result::Result<Option<f64>, String> {
        match f.get(i).map(|s| s.trim()) {
            None | Some("") => Ok(None),
            Some(s) => s.parse::<f64>().map(Some).map_err(|_| format!("'{name}': {what} '{s}' is not a number")),
        }
    };
    let text = |i: usize| f.get(i).map(|s| s.trim()).filter(|s| !s.is_empty()).map(str::to_string);
    let (east, north) = (num(1, "UTM east")?, num(2, "UTM north")?);
    let zone = num(3, "UTM zone")?;
    let band = text(4);
    let (lat, lon) = (num(5, "latitude")?, num(6, "longitude")?);
    let position = match (east, north, zone) {
        (Some(e), Some(n), Some(z)) => {
            if z.fract() != 0.0 || !(1.0..=60.0).contains(&z) {
                return Err(format!("'{name}': UTM zone {z} is not 1..60"));
            }
            let north_hemisphere = match (&band, lat) {
                (Some(b), _) => band_is_north(b.chars().next().unwrap_or('?'))
                    .ok_or_else(|| format!("'{name}': '{b}' is not a UTM latitude band"))?,
                (None, Some(lat)) => lat >= 0.0,
                (None, None) => return Err(format!("'{name}': UTM without band letter or latitude")),
            };
            Some(Position::Utm { east: e, north: n, zone: z as u8, north_hemisphere })
        }
        _ => match (lat, lon) {
            (Some(lat), Some(lon)) => Some(Position::LatLon { lat, lon }),
            _ => return Err(format!("'{name}': neither UTM nor lat/lon present")),
        },
    };
    if let Some(p) = &position {
        p.validate().map_err(|e| format!("'{name}': {e}"))?;
    }
    let heading_deg = num(9, "heading")?.map(|h| h as f32);
    Ok(Some(Item { path: path.to_string(), position, heading_deg, panorama_id: text(7), same_as: Vec::new(), time: text(13) }))
}

/// Parse a list of paths that must all follow the convention, or none of them (an unlabeled
/// set such as gmberton's toy dataset, whose items then have no position).
pub fn parse_names(paths: &[String], source: &Path) -> Result<Vec<Item>> {
    let mut items = Vec::with_capacity(paths.len());
    let mut labelled = None;
    for (i, p) in paths.iter().enumerate() {
        let parsed = parse_name(p).map_err(|m| DatasetError::parse(source, i as u64 + 1, m))?;
        let is = parsed.is_some();
        if *labelled.get_or_insert(is) != is {
            return Err(DatasetError::parse(
                source,
                i as u64 + 1,
                format!("'{p}' breaks the '@' naming used by the other files"),
            ));
        }
        items.push(parsed.unwrap_or_else(|| Item::new(p.clone())));
    }
    Ok(items)
}

/// Import `database/` and `queries/` (or `query/`) folders named by the convention.
pub fn import(dir: &Path) -> Result<Dataset> {
    let qsub = if dir.join("queries").is_dir() { "queries" } else { "query" };
    import_folders(dir, "database", qsub)
}

/// Import the folders `dir/db_sub` and `dir/query_sub` (searched recursively) named by the
/// convention; paths stay relative to `dir`.
pub fn import_folders(dir: &Path, db_sub: &str, query_sub: &str) -> Result<Dataset> {
    let db = super::list_images(dir, db_sub, true)?;
    let q = super::list_images(dir, query_sub, true)?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(Dataset {
        name,
        db: parse_names(&db, &dir.join(db_sub))?,
        queries: parse_names(&q, &dir.join(query_sub))?,
        positives: None,
        default_threshold: Some(25.0),
        leave_one_out: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::import::tests::data;

    #[test]
    fn parses_the_convention() {
        // An SF-XL style name, built from the UTM of 37.75472 N 122.43321 W (zone 10S).
        let u = vpr_geo::to_utm(37.75472, -122.43321).unwrap();
        let name = format!(
            "database/@{:.2}@{:.2}@10@S@37.75472@-122.43321@k9Pz4u-2c0hpcbd9JYIqVw@@120@@@@201311@@.jpg",
            u.easting, u.northing
        );
        let it = parse_name(&name).unwrap().unwrap();
        let Some(Position::Utm { east, north, zone: 10, north_hemisphere: true }) = it.position else { panic!() };
        assert!((east - u.easting).abs() < 0.006 && (north - u.northing).abs() < 0.006);
        assert_eq!(it.heading_deg, Some(120.0));
        assert_eq!(it.panorama_id.as_deref(), Some("k9Pz4u-2c0hpcbd9JYIqVw"));
        assert_eq!(it.time.as_deref(), Some("201311"));
        let (lat, lon) = it.position.unwrap().to_latlon().unwrap();
        assert!((lat - 37.75472).abs() < 1e-6 && (lon + 122.43321).abs() < 1e-6, "{lat} {lon}");

        // Southern band letter; lat/lon-only names.
        let s = parse_name("@0334786.00@6252080.00@56@H@-33.8688@151.2093@@@@@@@@@.jpg").unwrap().unwrap();
        assert!(matches!(s.position, Some(Position::Utm { north_hemisphere: false, .. })));
        let ll = parse_name("@@@@@48.85@2.35@@@@@@@@@.png").unwrap().unwrap();
        assert_eq!(ll.position, Some(Position::LatLon { lat: 48.85, lon: 2.35 }));
        assert_eq!(parse_name("queries/q1.jpg").unwrap(), None);
    }

    #[test]
    fn malformed_names_are_errors() {
        assert!(parse_name("@1@2@10@S@abc@1@.jpg").unwrap_err().contains("latitude 'abc'"));
        assert!(parse_name("@1@2@99@S@1@1@.jpg").unwrap_err().contains("zone 99"));
        assert!(parse_name("@1@2@10@O@1@1@.jpg").unwrap_err().contains("band"));
        assert!(parse_name("@1@2@.jpg").is_err());
        let mixed = vec!["@@@@@1@2@.jpg".to_string(), "plain.jpg".to_string()];
        let err = parse_names(&mixed, Path::new("list.txt")).unwrap_err().to_string();
        assert!(err.starts_with("list.txt:2:"), "{err}");
    }

    /// gmberton's real toy set uses the `database/` + `queries/` layout without coordinates.
    #[test]
    fn imports_unlabeled_sf_toy() {
        let ds = crate::import::import(&data("sf-toy"), None).unwrap();
        assert_eq!((ds.db.len(), ds.queries.len()), (17, 5));
        assert_eq!(ds.db[0].path, "database/db1.jpg");
        assert_eq!(ds.db[16].path, "database/db17.jpg");
        assert!(ds.db.iter().chain(&ds.queries).all(|i| i.position.is_none()));
    }
}
