//! A folder of equirectangular panoramas to a folder of perspective views and their
//! `database.csv` (path, lat, lon, heading, pitch, panorama) — the paper's database.
//!
//! Where each panorama was taken comes from a position CSV (any layout vpr reads: a path or file
//! name column, lat/lon or UTM, and the heading of the panorama's centre column) or, without one,
//! from the panorama's own EXIF GPS (360 cameras write it; `GPSImgDirection` is then the centre
//! heading). A panorama without a position, or one that cannot be read, is reported and skipped.
//! Views are written atomically and a rerun skips views already on disk, so an interrupted crop
//! resumes where it stopped; `database.csv` is rewritten at the end from every panorama done.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use vpr_data::ImageLimits;

use crate::crop::{check_equirectangular, render_views, ViewSpec};
use crate::exif;

/// Panoramas are larger than photos: up to 32768 px wide, 300 megapixels.
pub const PANORAMA_LIMITS: ImageLimits = ImageLimits { max_side: 32768, max_pixels: 300_000_000 };

/// A panorama's place: position and the compass heading of its centre column.
#[derive(Debug, Clone, PartialEq)]
pub struct PanoPlace {
    pub lat: f64,
    pub lon: f64,
    pub heading_deg: f64,
    /// Whether the heading was known (otherwise 0 was assumed: the centre looks north).
    pub heading_known: bool,
}

/// Places of panoramas from a position CSV, by path as written and by file name.
pub fn places_from_csv(csv: &Path) -> Result<HashMap<String, PanoPlace>, String> {
    let items = vpr_dataset::import::position_csv::read_items(csv).map_err(|e| e.to_string())?;
    let mut m = HashMap::new();
    for it in items {
        let Some(pos) = it.position else { continue };
        let (lat, lon) = pos.to_latlon().map_err(|e| format!("{}: {}: {e}", csv.display(), it.path))?;
        let place = PanoPlace { lat, lon, heading_deg: it.heading_deg.map_or(0.0, f64::from), heading_known: it.heading_deg.is_some() };
        if let Some(name) = Path::new(&it.path).file_name() {
            m.insert(name.to_string_lossy().into_owned(), place.clone());
        }
        m.insert(it.path, place);
    }
    Ok(m)
}

/// What a crop did.
#[derive(Debug, Default)]
pub struct CropReport {
    pub panoramas_done: usize,
    pub views_written: usize,
    /// Views already on disk from an earlier run.
    pub views_kept: usize,
    pub skipped: Vec<(PathBuf, String)>,
    /// Panoramas whose centre heading was unknown (assumed north).
    pub headings_assumed: usize,
    pub csv: PathBuf,
}

/// Cuts `views` out of every panorama into `out/images/<stem>_<yaw>.jpg` and writes
/// `out/database.csv`. `places`: positions by path or file name; `None` reads EXIF GPS.
/// `progress(done, total)` is called after each panorama.
pub fn crop_all(
    panoramas: &[PathBuf],
    places: Option<&HashMap<String, PanoPlace>>,
    views: &[ViewSpec],
    out: &Path,
    antialias: bool,
    quality: u8,
    mut progress: impl FnMut(usize, usize),
) -> Result<CropReport, String> {
    let img_dir = out.join("images");
    std::fs::create_dir_all(&img_dir).map_err(|e| format!("{}: cannot create: {e}", img_dir.display()))?;
    let mut rep = CropReport { csv: out.join("database.csv"), ..Default::default() };
    let mut rows: Vec<[String; 6]> = Vec::new();
    let mut stems: HashMap<String, PathBuf> = HashMap::new();
    for (k, p) in panoramas.iter().enumerate() {
        let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        if let Some(prev) = stems.insert(stem.clone(), p.clone()) {
            return Err(format!("{} and {}: two panoramas named {stem}; their views would overwrite each other", prev.display(), p.display()));
        }
        let place = match places {
            Some(m) => {
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                match m.get(&p.to_string_lossy().into_owned()).or_else(|| m.get(&name)) {
                    Some(pl) => Ok(pl.clone()),
                    None => Err("not in the position CSV".to_string()),
                }
            }
            None => match exif::read_file(p) {
                Ok(Some(g)) => match g.position() {
                    Some((lat, lon)) => Ok(PanoPlace { lat, lon, heading_deg: g.heading_deg.unwrap_or(0.0), heading_known: g.heading_deg.is_some() }),
                    None => Err("EXIF has no GPS position (give --positions CSV)".to_string()),
                },
                Ok(None) => Err("no EXIF GPS position (give --positions CSV)".to_string()),
                Err(e) => Err(e),
            },
        };
        let place = match place {
            Ok(pl) => pl,
            Err(e) => {
                rep.skipped.push((p.clone(), e));
                progress(k + 1, panoramas.len());
                continue;
            }
        };
        let names: Vec<String> = views.iter().map(|v| format!("{stem}_y{:03}_p{:+03}.jpg", v.yaw_deg.round() as i64, v.pitch_deg.round() as i64)).collect();
        let missing: Vec<usize> = (0..views.len()).filter(|&i| !img_dir.join(&names[i]).exists()).collect();
        if !missing.is_empty() {
            let pano = match vpr_data::load_rgb(p, PANORAMA_LIMITS) {
                Ok(img) => img,
                Err(e) => {
                    rep.skipped.push((p.clone(), e.problem));
                    progress(k + 1, panoramas.len());
                    continue;
                }
            };
            if let Err(e) = check_equirectangular(pano.width(), pano.height()) {
                rep.skipped.push((p.clone(), e));
                progress(k + 1, panoramas.len());
                continue;
            }
            let todo: Vec<ViewSpec> = missing.iter().map(|&i| views[i]).collect();
            let imgs = render_views(&pano, &todo, antialias)?;
            for (&i, img) in missing.iter().zip(&imgs) {
                let mut buf = Vec::new();
                image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, quality)
                    .encode_image(img)
                    .map_err(|e| format!("encoding {}: {e}", names[i]))?;
                let dst = img_dir.join(&names[i]);
                vpr_data::write_atomic(&dst, &buf).map_err(|e| format!("{}: cannot write: {e}", dst.display()))?;
            }
        }
        rep.views_written += missing.len();
        rep.views_kept += views.len() - missing.len();
        if !place.heading_known {
            rep.headings_assumed += 1;
        }
        for (v, name) in views.iter().zip(&names) {
            rows.push([
                format!("images/{name}"),
                format!("{:.7}", place.lat),
                format!("{:.7}", place.lon),
                format!("{:.2}", (place.heading_deg + v.yaw_deg).rem_euclid(360.0)),
                format!("{:.2}", v.pitch_deg),
                stem.clone(),
            ]);
        }
        rep.panoramas_done += 1;
        progress(k + 1, panoramas.len());
    }
    if rep.panoramas_done == 0 {
        return Err(format!("none of the {} panoramas could be cropped; nothing written", panoramas.len()));
    }
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["path", "lat", "lon", "heading", "pitch", "panorama"]).map_err(|e| e.to_string())?;
    for r in &rows {
        w.write_record(r).map_err(|e| e.to_string())?;
    }
    let bytes = w.into_inner().map_err(|e| e.to_string())?;
    vpr_data::write_atomic(&rep.csv, &bytes).map_err(|e| format!("{}: cannot write: {e}", rep.csv.display()))?;
    Ok(rep)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::crop::ring;

    #[test]
    fn a_folder_of_panoramas_becomes_views_a_manifest_and_resumes() {
        let t = tempfile::tempdir().unwrap();
        let pano = image::RgbImage::from_fn(512, 256, |x, y| image::Rgb([(x / 2) as u8, y as u8, 128]));
        let (a, b, bad) = (t.path().join("a.png"), t.path().join("b.png"), t.path().join("c.png"));
        pano.save(&a).unwrap();
        pano.save(&b).unwrap();
        image::RgbImage::new(100, 100).save(&bad).unwrap();
        let csv = t.path().join("panos.csv");
        std::fs::write(&csv, "path,lat,lon,heading\na.png,36.35,127.38,90\nb.png,36.3501,127.38,\nc.png,36.36,127.38,0\n").unwrap();
        let places = places_from_csv(&csv).unwrap();
        let views = ring(8, 10.0, 90.0, 64);
        let out = t.path().join("db");
        let panos = vec![a.clone(), b.clone(), bad.clone(), t.path().join("missing.png")];
        let r = crop_all(&panos, Some(&places), &views, &out, true, 90, |_, _| {}).unwrap();
        assert_eq!((r.panoramas_done, r.views_written, r.views_kept), (2, 16, 0));
        assert_eq!(r.skipped.len(), 2, "{:?}", r.skipped);
        assert!(r.skipped.iter().any(|(p, why)| p == &bad && why.contains("equirectangular")));
        assert_eq!(r.headings_assumed, 1);
        let text = std::fs::read_to_string(&r.csv).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "path,lat,lon,heading,pitch,panorama");
        assert_eq!(lines.len(), 17);
        // a's centre looks east: its yaw-45 view looks south-east.
        assert!(lines[2].starts_with("images/a_y045_p+10.jpg,36.3500000,127.3800000,135.00,10.00,a"), "{}", lines[2]);
        // The manifest reads back through the dataset importer.
        let items = vpr_dataset::import::position_csv::read_items(&r.csv).unwrap();
        assert_eq!(items.len(), 16);
        assert_eq!(items[1].heading_deg, Some(135.0));
        // A rerun keeps every view and writes none.
        let again = crop_all(&panos, Some(&places), &views, &out, true, 90, |_, _| {}).unwrap();
        assert_eq!((again.views_written, again.views_kept), (0, 16));
        assert_eq!(std::fs::read_to_string(&again.csv).unwrap(), text);
    }
}
