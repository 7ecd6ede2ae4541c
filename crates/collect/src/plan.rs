//! Where to take the database's pictures: sample points every S metres over an area.
//!
//! The paper samples its city on a 10 m grid. Points are laid out in the UTM zone of the area's
//! centre (a metric plane; a city spans far less than a zone), either on a grid aligned to
//! multiples of the spacing — the same area always gives the same points, and a grown area keeps
//! the old ones — or along road lines (an OpenStreetMap export as GeoJSON LineStrings), one point
//! every S metres of road, with points closer than S/2 to an earlier one dropped (crossings,
//! dual carriageways). Along roads each point records the road's bearing, which is where a street
//! camera looks.

use serde_json::Value;
use vpr_geo::{from_utm, to_utm_in_zone, zone_of, Utm, UtmZone};

/// A closed ring of (easting, northing).
type Ring = Vec<(f64, f64)>;

/// What to sample: polygons (outer ring, then holes) and road lines, as WGS84 (lat, lon).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Area {
    /// Each polygon: its outer ring first, then any holes; (lat, lon) per vertex.
    pub polygons: Vec<Vec<Vec<(f64, f64)>>>,
    pub lines: Vec<Vec<(f64, f64)>>,
}

impl Area {
    /// A latitude/longitude box.
    pub fn bbox(south: f64, west: f64, north: f64, east: f64) -> Result<Area, String> {
        if !(south < north && west < east) || south < -80.0 || north > 84.0 || west < -180.0 || east > 180.0 {
            return Err(format!("box {south},{west},{north},{east}: expected SOUTH,WEST,NORTH,EAST with south < north, west < east, within UTM's latitudes (-80..84)"));
        }
        Ok(Area { polygons: vec![vec![vec![(south, west), (south, east), (north, east), (north, west)]]], lines: vec![] })
    }

    /// `SOUTH,WEST,NORTH,EAST` in degrees.
    pub fn parse_bbox(s: &str) -> Result<Area, String> {
        let v: Vec<f64> = s.split(',').map(|x| x.trim().parse::<f64>()).collect::<Result<_, _>>().map_err(|_| format!("{s:?}: expected SOUTH,WEST,NORTH,EAST in degrees"))?;
        if v.len() != 4 {
            return Err(format!("{s:?}: expected 4 numbers SOUTH,WEST,NORTH,EAST, got {}", v.len()));
        }
        Area::bbox(v[0], v[1], v[2], v[3])
    }

    /// Polygons and lines of a GeoJSON text (a FeatureCollection, a Feature or a bare geometry;
    /// Polygon, MultiPolygon, LineString, MultiLineString; points and other types are ignored).
    pub fn from_geojson(text: &str) -> Result<Area, String> {
        let v: Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
        let mut a = Area::default();
        collect(&v, &mut a, 0)?;
        if a.polygons.is_empty() && a.lines.is_empty() {
            return Err("no Polygon, MultiPolygon, LineString or MultiLineString in the GeoJSON".into());
        }
        Ok(a)
    }

    fn all_points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.polygons.iter().flatten().flatten().chain(self.lines.iter().flatten()).copied()
    }
}

fn position(v: &Value) -> Result<(f64, f64), String> {
    let a = v.as_array().filter(|a| a.len() >= 2).ok_or("a GeoJSON position must be [lon, lat]")?;
    let (lon, lat) = (a[0].as_f64().ok_or("longitude is not a number")?, a[1].as_f64().ok_or("latitude is not a number")?);
    if !(lat.abs() <= 90.0 && lon.abs() <= 180.0) {
        return Err(format!("position [{lon}, {lat}] is out of range (GeoJSON order is [lon, lat])"));
    }
    Ok((lat, lon))
}

fn positions(v: &Value) -> Result<Vec<(f64, f64)>, String> {
    v.as_array().ok_or("expected an array of positions")?.iter().map(position).collect()
}

fn polygon(v: &Value) -> Result<Vec<Vec<(f64, f64)>>, String> {
    let rings: Vec<Vec<(f64, f64)>> = v.as_array().ok_or("a Polygon's coordinates must be an array of rings")?.iter().map(positions).collect::<Result<_, _>>()?;
    if rings.first().is_none_or(|r| r.len() < 3) {
        return Err("a Polygon needs an outer ring of at least 3 positions".into());
    }
    Ok(rings)
}

fn collect(v: &Value, a: &mut Area, depth: usize) -> Result<(), String> {
    if depth > 16 {
        return Err("GeoJSON nested too deeply".into());
    }
    let ty = v.get("type").and_then(Value::as_str).unwrap_or("");
    let coords = || v.get("coordinates").ok_or_else(|| format!("{ty} without coordinates"));
    match ty {
        "FeatureCollection" => {
            for f in v.get("features").and_then(Value::as_array).ok_or("FeatureCollection without features")? {
                collect(f, a, depth + 1)?;
            }
        }
        "Feature" => {
            if let Some(g) = v.get("geometry").filter(|g| !g.is_null()) {
                collect(g, a, depth + 1)?;
            }
        }
        "GeometryCollection" => {
            for g in v.get("geometries").and_then(Value::as_array).ok_or("GeometryCollection without geometries")? {
                collect(g, a, depth + 1)?;
            }
        }
        "Polygon" => a.polygons.push(polygon(coords()?)?),
        "MultiPolygon" => {
            for p in coords()?.as_array().ok_or("MultiPolygon coordinates must be an array")? {
                a.polygons.push(polygon(p)?);
            }
        }
        "LineString" => a.lines.push(positions(coords()?)?),
        "MultiLineString" => {
            for l in coords()?.as_array().ok_or("MultiLineString coordinates must be an array")? {
                a.lines.push(positions(l)?);
            }
        }
        _ => {}
    }
    Ok(())
}

/// One planned capture point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanPoint {
    pub lat: f64,
    pub lon: f64,
    pub easting: f64,
    pub northing: f64,
    /// Compass bearing of the road at this point (roads mode only).
    pub bearing_deg: Option<f64>,
}

/// A plan: its points and what they cover.
#[derive(Debug, Clone)]
pub struct Plan {
    pub points: Vec<PlanPoint>,
    pub zone: UtmZone,
    pub spacing_m: f64,
    /// Area of the polygons in square metres (0 when only lines were given).
    pub area_m2: f64,
    /// Road length sampled, metres (0 on a grid).
    pub road_m: f64,
    /// Outlines for the picture, in UTM.
    rings: Vec<Ring>,
    lines: Vec<Ring>,
}

/// Most points a plan may hold (a 10 m grid over ~5,000 km^2); above it, choose a smaller area or a
/// wider spacing.
pub const MAX_POINTS: usize = 50_000_000;

/// Samples `area` every `spacing_m` metres: along its lines when it has any (clipped to its
/// polygons, if those exist too), otherwise on a grid inside its polygons.
pub fn plan(area: &Area, spacing_m: f64) -> Result<Plan, String> {
    if !(spacing_m.is_finite() && spacing_m >= 0.5) {
        return Err(format!("spacing {spacing_m} m: must be at least 0.5 m"));
    }
    let n = area.all_points().count();
    if n == 0 {
        return Err("the area is empty".into());
    }
    let (sl, so) = area.all_points().fold((0.0, 0.0), |(a, b), (la, lo)| (a + la, b + lo));
    let zone = zone_of(sl / n as f64, so / n as f64).map_err(|e| e.to_string())?;
    let proj = |&(lat, lon): &(f64, f64)| -> Result<(f64, f64), String> {
        let u = to_utm_in_zone(lat, lon, zone).map_err(|e| e.to_string())?;
        Ok((u.easting, u.northing))
    };
    let polys: Vec<Vec<Ring>> = area.polygons.iter().map(|p| p.iter().map(|r| r.iter().map(proj).collect()).collect()).collect::<Result<_, _>>()?;
    let lines: Vec<Ring> = area.lines.iter().map(|l| l.iter().map(proj).collect()).collect::<Result<_, _>>()?;
    let area_m2: f64 = polys.iter().map(|p| p.iter().enumerate().map(|(i, r)| if i == 0 { ring_area(r) } else { -ring_area(r) }).sum::<f64>()).sum();
    let inside = |x: f64, y: f64| polys.is_empty() || polys.iter().any(|p| p.iter().filter(|r| in_ring(r, x, y)).count() % 2 == 1);
    let mut pts: Vec<(f64, f64, Option<f64>)> = Vec::new();
    let mut road_m = 0.0;
    if !lines.is_empty() {
        let total: f64 = lines.iter().map(|l| l.windows(2).map(|w| (w[1].0 - w[0].0).hypot(w[1].1 - w[0].1)).sum::<f64>()).sum();
        if total / spacing_m > MAX_POINTS as f64 {
            return Err(format!("{:.0} km of road at {spacing_m} m spacing is over {MAX_POINTS} points; use a wider spacing", total / 1000.0));
        }
        let mut kept = SpacingGrid::new(spacing_m / 2.0);
        for l in &lines {
            // Distance to the next sample along this line; the line's start is sampled.
            let mut to_next = 0.0;
            for w in l.windows(2) {
                let (a, b) = (w[0], w[1]);
                let len = (b.0 - a.0).hypot(b.1 - a.1);
                if len == 0.0 {
                    continue;
                }
                let bearing = (b.0 - a.0).atan2(b.1 - a.1).to_degrees().rem_euclid(360.0);
                let mut t = to_next;
                while t <= len {
                    let (x, y) = (a.0 + (b.0 - a.0) * t / len, a.1 + (b.1 - a.1) * t / len);
                    if inside(x, y) && kept.insert(x, y) {
                        pts.push((x, y, Some(bearing)));
                    }
                    t += spacing_m;
                }
                to_next = t - len;
                if inside((a.0 + b.0) / 2.0, (a.1 + b.1) / 2.0) {
                    road_m += len;
                }
            }
        }
    } else {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for &(x, y) in polys.iter().flatten().flatten() {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
        let (i0, i1) = ((x0 / spacing_m).ceil() as i64, (x1 / spacing_m).floor() as i64);
        let (j0, j1) = ((y0 / spacing_m).ceil() as i64, (y1 / spacing_m).floor() as i64);
        let cells = ((i1 - i0 + 1).max(0) as f64) * ((j1 - j0 + 1).max(0) as f64);
        if cells > MAX_POINTS as f64 * 4.0 || area_m2 / (spacing_m * spacing_m) > MAX_POINTS as f64 {
            return Err(format!("{:.1} km^2 at {spacing_m} m spacing is over {MAX_POINTS} points; use a smaller area or a wider spacing", area_m2 / 1e6));
        }
        for j in j0..=j1 {
            for i in i0..=i1 {
                let (x, y) = (i as f64 * spacing_m, j as f64 * spacing_m);
                if inside(x, y) {
                    pts.push((x, y, None));
                }
            }
        }
    }
    let points = pts
        .into_iter()
        .map(|(x, y, b)| {
            let (lat, lon) = from_utm(Utm { easting: x, northing: y, zone }).map_err(|e| e.to_string())?;
            Ok(PlanPoint { lat, lon, easting: x, northing: y, bearing_deg: b })
        })
        .collect::<Result<Vec<_>, String>>()?;
    Ok(Plan { points, zone, spacing_m, area_m2, road_m, rings: polys.into_iter().flatten().collect(), lines })
}

/// Absolute shoelace area of a ring.
fn ring_area(r: &[(f64, f64)]) -> f64 {
    let n = r.len();
    (0..n).map(|i| r[i].0 * r[(i + 1) % n].1 - r[(i + 1) % n].0 * r[i].1).sum::<f64>().abs() / 2.0
}

/// Even-odd point-in-ring test (the ring may or may not repeat its first vertex).
fn in_ring(r: &[(f64, f64)], x: f64, y: f64) -> bool {
    let n = r.len();
    let mut inside = false;
    let mut j = n.wrapping_sub(1);
    for i in 0..n {
        let (xi, yi) = r[i];
        let (xj, yj) = r[j];
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
        j = i;
    }
    inside
}

/// Kept points hashed by cell, to drop a point closer than `min` to a kept one.
struct SpacingGrid {
    min: f64,
    cells: std::collections::HashMap<(i64, i64), Vec<(f64, f64)>>,
}

impl SpacingGrid {
    fn new(min: f64) -> Self {
        SpacingGrid { min, cells: Default::default() }
    }
    fn insert(&mut self, x: f64, y: f64) -> bool {
        let c = ((x / self.min).floor() as i64, (y / self.min).floor() as i64);
        for dx in -1..=1 {
            for dy in -1..=1 {
                if let Some(v) = self.cells.get(&(c.0 + dx, c.1 + dy)) {
                    if v.iter().any(|p| (p.0 - x).hypot(p.1 - y) < self.min) {
                        return false;
                    }
                }
            }
        }
        self.cells.entry(c).or_default().push((x, y));
        true
    }
}

impl Plan {
    /// `id, lat, lon, easting, northing, zone, bearing` rows.
    pub fn to_csv(&self) -> Vec<u8> {
        let mut s = String::from("id,lat,lon,easting,northing,zone,bearing\n");
        let z = format!("{}{}", self.zone.number, if self.zone.north { 'N' } else { 'S' });
        for (i, p) in self.points.iter().enumerate() {
            let b = p.bearing_deg.map(|b| format!("{b:.1}")).unwrap_or_default();
            s.push_str(&format!("{i},{:.7},{:.7},{:.2},{:.2},{z},{b}\n", p.lat, p.lon, p.easting, p.northing));
        }
        s.into_bytes()
    }

    /// A picture of the points over the area's outline, with a scale bar.
    pub fn picture(&self, title: &str) -> vpr_plot::Scene {
        use vpr_plot::{Anchor, Rgb, Scene};
        let (w, h, m) = (900.0, 900.0, 50.0);
        let mut s = Scene::new(w as u32, h as u32);
        let all = self.rings.iter().chain(&self.lines).flatten().copied().chain(self.points.iter().map(|p| (p.easting, p.northing)));
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for (x, y) in all {
            x0 = x0.min(x);
            y0 = y0.min(y);
            x1 = x1.max(x);
            y1 = y1.max(y);
        }
        let span = (x1 - x0).max(y1 - y0).max(1.0);
        let k = (w - 2.0 * m) / span;
        let to = |x: f64, y: f64| (m + (x - x0) * k, h - m - (y - y0) * k);
        for r in &self.rings {
            let mut pts: Vec<(f64, f64)> = r.iter().map(|&(x, y)| to(x, y)).collect();
            if let Some(&f) = pts.first() {
                pts.push(f);
            }
            s.line(pts, Rgb::GREY, 1.5, false);
        }
        for l in &self.lines {
            s.line(l.iter().map(|&(x, y)| to(x, y)).collect(), Rgb::LIGHT, 1.0, false);
        }
        let r = (self.spacing_m * k * 0.3).clamp(0.6, 3.0);
        // Past ~50k points a 900-px picture is solid anyway; draw every n-th (the caption gives
        // the true count) so the SVG stays a few MB.
        let step = self.points.len().div_ceil(50_000).max(1);
        for p in self.points.iter().step_by(step) {
            let (x, y) = to(p.easting, p.northing);
            s.circle(x, y, r, vpr_plot::scene::PALETTE[0]);
        }
        // Scale bar: a round length near a fifth of the width.
        let target = span / 5.0;
        let mag = 10f64.powf(target.log10().floor());
        let bar = [1.0, 2.0, 5.0, 10.0].iter().map(|f| f * mag).rfind(|&b| b <= target).unwrap_or(mag);
        s.line(vec![(m, h - m / 2.0), (m + bar * k, h - m / 2.0)], Rgb::BLACK, 3.0, false);
        let label = if bar >= 1000.0 { format!("{} km", bar / 1000.0) } else { format!("{bar} m") };
        s.text(m + bar * k + 8.0, h - m / 2.0, label, 2, Anchor::Start);
        let sub = format!(
            "{} points, {} m spacing, UTM {}{}{}",
            self.points.len(),
            self.spacing_m,
            self.zone.number,
            if self.zone.north { 'N' } else { 'S' },
            if self.road_m > 0.0 { format!(", {:.1} km of road", self.road_m / 1000.0) } else { format!(", {:.3} km^2", self.area_m2 / 1e6) }
        );
        s.text(w / 2.0, 18.0, vpr_plot::scene::clip(title, 50), 2, Anchor::Middle);
        s.text(w / 2.0, 38.0, sub, 1, Anchor::Middle);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn daejeon_bbox() -> Area {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/ground-truth-only/daejeon520/database.csv");
        let (mut s, mut w, mut n, mut e) = (90.0f64, 180.0f64, -90.0f64, -180.0f64);
        for line in std::fs::read_to_string(p).unwrap().lines() {
            let f: Vec<&str> = line.split(',').collect();
            let (Ok(lat), Ok(lon)) = (f[1].trim().parse::<f64>(), f[2].trim().parse::<f64>()) else { continue };
            s = s.min(lat);
            n = n.max(lat);
            w = w.min(lon);
            e = e.max(lon);
        }
        Area::bbox(s, w, n, e).unwrap()
    }

    #[test]
    fn a_grid_over_the_daejeon520_box_covers_it_at_the_spacing() {
        let area = daejeon_bbox();
        let p = plan(&area, 100.0).unwrap();
        // One point per 100 m x 100 m cell, up to the edge effects of the box's perimeter.
        let expect = p.area_m2 / 1e4;
        let n = p.points.len() as f64;
        assert!((n - expect).abs() < 0.02 * expect + 200.0, "{n} points for {expect:.0} cells");
        let [s, w, no, e] = {
            let r = &area.polygons[0][0];
            [r[0].0, r[0].1, r[2].0, r[2].1]
        };
        // Every point is inside the box (to the projection's precision) and on the grid.
        for q in &p.points {
            assert!(q.lat >= s - 1e-6 && q.lat <= no + 1e-6 && q.lon >= w - 1e-6 && q.lon <= e + 1e-6);
            assert!((q.easting / 100.0 - (q.easting / 100.0).round()).abs() < 1e-9);
        }
        // Deterministic.
        assert_eq!(plan(&area, 100.0).unwrap().points, p.points);
        // Neighbours are the spacing apart on the ground, not just in UTM (haversine is spherical:
        // east-west at 36 N it reads ~0.3 % short of the ellipsoid).
        let a = p.points[0];
        let b = p.points.iter().find(|q| (q.northing - a.northing).abs() < 1e-6 && (q.easting - a.easting - 100.0).abs() < 1e-6).unwrap();
        let d = vpr_geo::haversine(a.lat, a.lon, b.lat, b.lon);
        assert!((d - 100.0).abs() < 0.5, "{d}");
    }

    #[test]
    fn roads_are_sampled_along_their_length_and_crossings_not_twice() {
        // Two 1 km roads crossing at right angles, as GeoJSON (lon, lat order).
        let (lat, lon) = (36.35f64, 127.38f64);
        let dlat = 500.0 / 111_000.0;
        let dlon = 500.0 / (111_000.0 * lat.to_radians().cos());
        let gj = format!(
            r#"{{"type":"FeatureCollection","features":[
              {{"type":"Feature","properties":{{}},"geometry":{{"type":"LineString","coordinates":[[{},{}],[{},{}]]}}}},
              {{"type":"Feature","properties":{{}},"geometry":{{"type":"LineString","coordinates":[[{},{}],[{},{}]]}}}},
              {{"type":"Feature","properties":{{}},"geometry":{{"type":"Point","coordinates":[{lon},{lat}]}}}}]}}"#,
            lon - dlon, lat, lon + dlon, lat, lon, lat - dlat, lon, lat + dlat
        );
        let area = Area::from_geojson(&gj).unwrap();
        assert_eq!(area.lines.len(), 2);
        let p = plan(&area, 10.0).unwrap();
        // ~101 points per road, minus the one shared at the crossing.
        assert!((195..=203).contains(&p.points.len()), "{}", p.points.len());
        for (i, a) in p.points.iter().enumerate() {
            for b in &p.points[i + 1..] {
                assert!((a.easting - b.easting).hypot(a.northing - b.northing) >= 5.0);
            }
        }
        // The east-west road's points look east (or west), the other's north.
        let b = p.points[1].bearing_deg.unwrap();
        assert!((b - 90.0).abs() < 2.0, "{b}");
        assert!(p.points.iter().any(|q| q.bearing_deg.is_some_and(|b| !(2.0..=358.0).contains(&b))));
    }

    #[test]
    fn a_polygon_with_a_hole_leaves_the_hole_empty() {
        let ring = |c: (f64, f64), r: f64| {
            let pts: Vec<String> = [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0)]
                .iter()
                .map(|(a, b)| format!("[{},{}]", c.1 + a * r, c.0 + b * r))
                .collect();
            format!("[{}]", pts.join(","))
        };
        let c = (55.7, 13.19);
        let gj = format!(r#"{{"type":"Polygon","coordinates":[{},{}]}}"#, ring(c, 0.002), ring(c, 0.001));
        let p = plan(&Area::from_geojson(&gj).unwrap(), 20.0).unwrap();
        assert!(!p.points.is_empty());
        assert!(p.points.iter().all(|q| (q.lat - c.0).abs() > 0.001 || (q.lon - c.1).abs() > 0.001));
        assert!((p.points.len() as f64 - p.area_m2 / 400.0).abs() < 0.1 * p.area_m2 / 400.0);
    }

    #[test]
    fn bad_areas_are_refused_with_the_reason() {
        assert!(Area::parse_bbox("1,2,3").unwrap_err().contains("4 numbers"));
        assert!(Area::parse_bbox("3,2,1,4").unwrap_err().contains("south < north"));
        assert!(Area::from_geojson(r#"{"type":"Point","coordinates":[1,2]}"#).unwrap_err().contains("no Polygon"));
        assert!(Area::from_geojson(r#"{"type":"LineString","coordinates":[[200,2],[1,2]]}"#).unwrap_err().contains("out of range"));
        let big = Area::bbox(30.0, 100.0, 40.0, 110.0).unwrap();
        assert!(plan(&big, 10.0).unwrap_err().contains("wider spacing"));
    }
}
