//! Qualitative results: each row a query and its top-4 retrievals, framed green when correct and
//! red when wrong (the SPVP paper's qualitative figures).

use std::path::Path;
use std::sync::Arc;

use vpr_plot::scene::{clip, Anchor, Rgb, Scene};

const CELL_W: u32 = 200;
const CELL_H: u32 = 150;
const THUMB_W: u32 = 184;
const THUMB_H: u32 = 118;

/// One row: the query image and its top results (image, correct?, score).
pub struct Row {
    pub query: std::path::PathBuf,
    pub query_label: String,
    pub results: Vec<(std::path::PathBuf, bool, f32)>,
}

/// A thumbnail fitted into THUMB_W x THUMB_H (aspect kept); a grey card when unreadable.
fn thumb(path: &Path) -> Arc<image::RgbImage> {
    match vpr_data::load_rgb(path, vpr_data::ImageLimits::default()) {
        Ok(img) => {
            let (w, h) = img.dimensions();
            let s = (THUMB_W as f64 / w as f64).min(THUMB_H as f64 / h as f64);
            let (tw, th) = (((w as f64 * s).round() as u32).max(1), ((h as f64 * s).round() as u32).max(1));
            Arc::new(image::imageops::resize(&img, tw, th, image::imageops::FilterType::Triangle))
        }
        Err(_) => Arc::new(image::RgbImage::from_pixel(THUMB_W, THUMB_H, image::Rgb([200, 200, 200]))),
    }
}

pub fn render(title: &str, rows: &[Row]) -> Scene {
    let cols = 1 + rows.iter().map(|r| r.results.len()).max().unwrap_or(0);
    let top = 50.0;
    let mut s = Scene::new((cols as u32 * CELL_W + 20).max(500), top as u32 + rows.len() as u32 * CELL_H + 10);
    s.text(10.0, 22.0, clip(title, (s.width as usize - 20) / 16), 2, Anchor::Start);
    for (r, row) in rows.iter().enumerate() {
        let y0 = top + (r as u32 * CELL_H) as f64;
        let cells = std::iter::once((&row.query, None, row.query_label.clone()))
            .chain(row.results.iter().enumerate().map(|(i, (p, ok, sc))| (p, Some(*ok), format!("#{} {sc:.3}", i + 1))));
        for (c, (path, ok, label)) in cells.enumerate() {
            let x0 = 10.0 + (c as u32 * CELL_W) as f64;
            let t = thumb(path);
            let (ix, iy) = (x0 + ((THUMB_W - t.width()) / 2) as f64 + 8.0, y0 + ((THUMB_H - t.height()) / 2) as f64 + 4.0);
            let frame = match ok {
                None => Rgb(60, 90, 200),
                Some(true) => Rgb::GREEN,
                Some(false) => Rgb::RED,
            };
            s.rect(ix - 4.0, iy - 4.0, t.width() as f64 + 8.0, t.height() as f64 + 8.0, Some(frame), None);
            s.image(ix, iy, t);
            s.text(x0 + 8.0 + THUMB_W as f64 / 2.0, y0 + THUMB_H as f64 + 20.0, clip(&label, 11), 2, Anchor::Middle);
        }
    }
    s
}
