//! The map of the database at any zoom: the server bins the positions inside the visible box into
//! grid cells, so the page receives at most one entry per few screen pixels however large the
//! city (a level of detail that follows the zoom), instead of every point.
//!
//! Positions are projected once, when the router is built, onto the page's plane: metres east and
//! north of the database's mean position (equirectangular; at city scale its distortion is far
//! below retrieval error), or frame numbers for sequence databases. The points are kept sorted by
//! x, so a box touches only the points in its x-range: binning 259,040 points takes a few
//! milliseconds.

use axum::extract::{RawQuery, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use std::sync::Arc;
use vpr_core::Place;

use crate::app::App;
use crate::error::{ApiError, ErrorCode};
use crate::images::query_params;

/// Metres per degree of latitude, and of longitude at the equator (the page uses the same).
const M_PER_DEG_LAT: f64 = 110_574.0;
const M_PER_DEG_LON: f64 = 111_320.0;
/// Most grid cells one request may ask for (a 4K screen at 2 px per cell is ~2M; a page asks for
/// ~3 px cells, ~65k on a laptop screen).
pub const MAX_CELLS: usize = 1 << 20;
/// A box holding at most this many points gets every point on its own, with its id (hover
/// labels): the deepest level of detail.
pub const IDS_UP_TO: usize = 5_000;

/// The page's plane.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Plane {
    /// Metres east and north of (`lat0`, `lon0`); `cos0` = cos(lat0).
    Geo { lat0: f64, lon0: f64, cos0: f64 },
    /// x = frame number, y = 0.
    Frame,
}

impl Plane {
    /// The plane of a database: geographic when any image has a position, else frames when any
    /// has a frame number, else none (nothing to draw).
    pub fn of(items: &[Place]) -> Option<Plane> {
        let geo: Vec<(f64, f64)> = items.iter().filter_map(Place::lat_lon).collect();
        if !geo.is_empty() {
            let n = geo.len() as f64;
            let lat0 = geo.iter().map(|p| p.0).sum::<f64>() / n;
            let lon0 = geo.iter().map(|p| p.1).sum::<f64>() / n;
            return Some(Plane::Geo { lat0, lon0, cos0: (lat0.to_radians()).cos() });
        }
        items.iter().any(|it| it.frame.is_some()).then_some(Plane::Frame)
    }

    pub fn project(&self, it: &Place) -> Option<[f64; 2]> {
        match *self {
            Plane::Geo { lat0, lon0, cos0 } => {
                let (lat, lon) = it.lat_lon()?;
                Some([(lon - lon0) * cos0 * M_PER_DEG_LON, (lat - lat0) * M_PER_DEG_LAT])
            }
            Plane::Frame => it.frame.map(|f| [f as f64, 0.0]),
        }
    }
}

/// The positioned database images on the plane, sorted by x.
pub struct MapPoints {
    pub plane: Option<Plane>,
    /// (x, y, ordinal), ascending x.
    pts: Vec<(f32, f32, u32)>,
    /// [min x, min y, max x, max y]; None when nothing is positioned.
    pub bounds: Option<[f64; 4]>,
}

/// What one box looks like at one cell size.
#[derive(Debug, Default, PartialEq, Serialize)]
pub struct Binned {
    /// The cell side used (plane units).
    pub cell: f64,
    /// Points inside the box.
    pub total: usize,
    /// Cells holding two or more points, flat: x, y (their mean position), count, ...
    pub clusters: Vec<f32>,
    /// Cells holding one point, flat: x, y, ...; every point in the box when it holds at most
    /// `ids_up_to` of them (then `clusters` is empty).
    pub points: Vec<f32>,
    /// The database ordinal of each of `points` (integers, exact at any database size).
    pub ordinals: Vec<u32>,
    /// The ids of `points`, in order, when the box holds at most `ids_up_to` points.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ids: Option<Vec<String>>,
}

impl MapPoints {
    pub fn new(items: &[Place]) -> MapPoints {
        let plane = Plane::of(items);
        let mut pts: Vec<(f32, f32, u32)> = match plane {
            Some(p) => items.iter().enumerate().filter_map(|(i, it)| p.project(it).map(|[x, y]| (x as f32, y as f32, i as u32))).collect(),
            None => Vec::new(),
        };
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let bounds = (!pts.is_empty()).then(|| {
            let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
            for &(x, y, _) in &pts {
                b = [b[0].min(x as f64), b[1].min(y as f64), b[2].max(x as f64), b[3].max(y as f64)];
            }
            b
        });
        MapPoints { plane, pts, bounds }
    }

    pub fn len(&self) -> usize {
        self.pts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// Bins the points of the box [x0, x1) x [y0, y1) into square cells of side `cell`, the
    /// grid anchored at the origin of the plane (so a pan does not move cell borders, and a
    /// point stays in its cluster while the view moves). A box of at most `ids_up_to` points
    /// gets them all, unbinned, with their ids (images taken at one spot, like the yaws of a
    /// panorama, would otherwise always share a cell).
    pub fn bin(&self, bbox: [f64; 4], cell: f64, items: &[Place], ids_up_to: usize) -> Result<Binned, String> {
        let [x0, y0, x1, y1] = bbox;
        if !(bbox.iter().all(|v| v.is_finite()) && x1 > x0 && y1 > y0) {
            return Err(format!("bbox must be four finite numbers x0,y0,x1,y1 with x0 < x1 and y0 < y1, not {bbox:?}"));
        }
        if !(cell.is_finite() && cell > 0.0) {
            return Err(format!("cell must be a positive number, not {cell}"));
        }
        let (gx0, gy0) = ((x0 / cell).floor(), (y0 / cell).floor());
        let (nx, ny) = ((x1 / cell).ceil() - gx0, (y1 / cell).ceil() - gy0);
        if nx * ny > MAX_CELLS as f64 {
            return Err(format!("{nx} x {ny} cells is more than {MAX_CELLS}: ask for larger cells or a smaller box"));
        }
        let (nx, ny) = (nx.max(1.0) as usize, ny.max(1.0) as usize);
        let lo = self.pts.partition_point(|p| (p.0 as f64) < x0);
        let hi = self.pts.partition_point(|p| (p.0 as f64) < x1);
        // Per cell: count, sums for the mean, and the ordinal of its first point.
        let mut count = vec![0u32; nx * ny];
        let mut sum = vec![[0f64; 2]; nx * ny];
        let mut first = vec![0u32; nx * ny];
        let mut total = 0;
        for &(x, y, o) in &self.pts[lo..hi] {
            let (xf, yf) = (x as f64, y as f64);
            if yf < y0 || yf >= y1 {
                continue;
            }
            let cx = ((xf / cell).floor() - gx0).clamp(0.0, (nx - 1) as f64) as usize;
            let cy = ((yf / cell).floor() - gy0).clamp(0.0, (ny - 1) as f64) as usize;
            let c = cy * nx + cx;
            if count[c] == 0 {
                first[c] = o;
            }
            count[c] += 1;
            sum[c][0] += xf;
            sum[c][1] += yf;
            total += 1;
        }
        // A tenth of a unit (10 cm, or a tenth of a frame) is finer than any screen shows, and
        // keeps the numbers short on the wire.
        let r = |v: f64| ((v * 10.0).round() / 10.0) as f32;
        let mut out = Binned { cell, total, ..Default::default() };
        if total <= ids_up_to {
            let inside = self.pts[lo..hi].iter().filter(|p| (p.1 as f64) >= y0 && (p.1 as f64) < y1);
            let mut ids = Vec::with_capacity(total);
            for &(x, y, o) in inside {
                out.points.extend([r(x as f64), r(y as f64)]);
                out.ordinals.push(o);
                ids.push(items[o as usize].id.clone());
            }
            out.ids = Some(ids);
            return Ok(out);
        }
        for c in 0..nx * ny {
            match count[c] {
                0 => {}
                1 => {
                    out.points.extend([r(sum[c][0]), r(sum[c][1])]);
                    out.ordinals.push(first[c]);
                }
                n => {
                    let k = n as f64;
                    out.clusters.extend([r(sum[c][0] / k), r(sum[c][1] / k), n as f32]);
                }
            }
        }
        Ok(out)
    }
}

/// `GET /v1/map`: what the page needs before drawing: counts, the plane, the bounds, limits and
/// the optional tile layer.
pub(crate) async fn summary(State(app): State<Arc<App>>) -> Response {
    let snap = app.snap();
    let m = &snap.map;
    let body = serde_json::json!({
        "count": snap.items.len(),
        "with_position": snap.with_position,
        "with_frame": snap.with_frame,
        "plane": m.plane,
        "bounds": m.bounds,
        "max_cells": MAX_CELLS,
        "max_upload_bytes": app.cfg.max_upload_bytes,
        "default_top": app.cfg.default_top,
        "max_top": app.cfg.max_top,
        "tiles": app.cfg.tile_url,
    });
    ([(header::CACHE_CONTROL, "no-cache")], Json(body)).into_response()
}

/// `GET /v1/map/points?bbox=x0,y0,x1,y1&cell=C`: the box's points binned into cells of side C
/// (plane units; see [`MapPoints::bin`]).
pub(crate) async fn points(State(app): State<Arc<App>>, RawQuery(q): RawQuery) -> Result<Response, ApiError> {
    let bad = |m: String| ApiError::new(ErrorCode::BadRequest, m);
    let (mut bbox, mut cell) = (None, None);
    for (k, v) in query_params(&q) {
        match k.as_str() {
            "bbox" => {
                let parts: Vec<f64> = v.split(',').map(|s| s.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| bad(format!("bbox must be x0,y0,x1,y1 (numbers), not {v:?}")))?;
                let [a, b, c, d] = parts[..] else { return Err(bad(format!("bbox must be four numbers x0,y0,x1,y1, not {v:?}"))) };
                bbox = Some([a, b, c, d]);
            }
            "cell" => cell = Some(v.parse::<f64>().map_err(|_| bad(format!("cell must be a number, not {v:?}")))?),
            _ => return Err(bad(format!("unknown parameter {k:?}: /v1/map/points takes bbox and cell"))),
        }
    }
    let (Some(bbox), Some(cell)) = (bbox, cell) else { return Err(bad("/v1/map/points needs bbox=x0,y0,x1,y1 and cell=C (plane units, see /v1/map)".into())) };
    let snap = app.snap();
    let binned = snap.map.bin(bbox, cell, &snap.items, IDS_UP_TO).map_err(bad)?;
    Ok(([(header::CACHE_CONTROL, "no-cache")], Json(binned)).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn place(i: usize, lat: f64, lon: f64) -> Place {
        let mut p = Place::new(format!("p{i}"), format!("/x/p{i}.jpg"));
        (p.lat, p.lon) = (Some(lat), Some(lon));
        p
    }

    #[test]
    fn every_point_in_the_box_is_counted_once_at_every_cell_size() {
        // A 40 x 25 grid of places 10 m apart about (36.35, 127.38), and one without a position.
        let mut items = Vec::new();
        for i in 0..40 {
            for j in 0..25 {
                items.push(place(items.len(), 36.35 + j as f64 * 10.0 / M_PER_DEG_LAT, 127.38 + i as f64 * 10.0 / (M_PER_DEG_LON * 36.35f64.to_radians().cos())));
            }
        }
        items.push(Place::new("nowhere", "/x/n.jpg"));
        let m = MapPoints::new(&items);
        assert_eq!(m.len(), 1000);
        let b = m.bounds.unwrap();
        assert!((b[2] - b[0] - 390.0).abs() < 0.5 && (b[3] - b[1] - 240.0).abs() < 0.5, "{b:?}");
        let whole = [b[0] - 1.0, b[1] - 1.0, b[2] + 1.0, b[3] + 1.0];
        for cell in [1.0, 5.0, 25.0, 100.0, 1000.0] {
            let r = m.bin(whole, cell, &items, 0).unwrap();
            let in_clusters: f32 = r.clusters.chunks(3).map(|c| c[2]).sum();
            assert_eq!(in_clusters as usize + r.points.len() / 2, 1000, "cell {cell}");
            assert_eq!(r.ordinals.len() * 2, r.points.len());
            assert_eq!(r.total, 1000);
            // 10 m spacing: cells under 10 m hold one point each; 1 km holds all in one or a few.
            if cell < 10.0 {
                assert!(r.clusters.is_empty() && r.points.len() == 2000 && r.ids.is_none());
            }
            if cell >= 1000.0 {
                assert!(r.clusters.len() / 3 <= 4 && r.points.is_empty());
            }
        }
        // Few points in the box: all of them, unbinned, with their ids, even at a coarse cell.
        let r = m.bin([b[0] - 1.0, b[1] - 1.0, b[0] + 15.0, b[1] + 15.0], 1000.0, &items, IDS_UP_TO).unwrap();
        assert!(r.clusters.is_empty() && r.points.len() == 8);
        let mut ords = r.ordinals.clone();
        ords.sort();
        assert_eq!(ords, [0, 1, 25, 26]);
        let mut ids = r.ids.unwrap();
        ids.sort();
        assert_eq!(ids, ["p0", "p1", "p25", "p26"]);
        // Cluster positions are the mean of their points.
        let r = m.bin(whole, 1000.0, &items, 0).unwrap();
        let (sx, n): (f64, f64) = r.clusters.chunks(3).fold((0.0, 0.0), |(s, n), c| (s + c[0] as f64 * c[2] as f64, n + c[2] as f64));
        assert!((sx / n - (b[0] + b[2]) / 2.0).abs() < 0.5, "{}", sx / n);
    }

    #[test]
    fn bad_boxes_and_cells_are_refused() {
        let items = vec![place(0, 1.0, 2.0)];
        let m = MapPoints::new(&items);
        let bin = |b, c| m.bin(b, c, &items, IDS_UP_TO);
        assert!(bin([0.0, 0.0, -1.0, 1.0], 1.0).unwrap_err().contains("x0 < x1"));
        assert!(bin([0.0, 0.0, 1.0, f64::NAN], 1.0).is_err());
        assert!(bin([0.0, 0.0, 1.0, 1.0], 0.0).unwrap_err().contains("positive"));
        assert!(bin([0.0, 0.0, 1e6, 1e6], 1.0).unwrap_err().contains("cells is more than"));
    }

    #[test]
    fn sequences_are_drawn_by_frame_number() {
        let items: Vec<Place> = (0..5).map(|i| Place { frame: Some(i * 3), ..Place::new(format!("f{i}"), "x") }).collect();
        let m = MapPoints::new(&items);
        assert_eq!(m.plane, Some(Plane::Frame));
        assert_eq!(m.bounds, Some([0.0, 0.0, 12.0, 0.0]));
        let r = m.bin([-1.0, -1.0, 13.0, 1.0], 2.0, &items, 0).unwrap();
        assert_eq!(r.points.len() / 2, 5);
        assert_eq!(MapPoints::new(&[Place::new("a", "b")]).plane, None);
    }
}
