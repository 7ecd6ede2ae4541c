//! All database positions within a radius of each query position.
//!
//! The search runs in a plane so that the [`GridIndex`] can be used:
//! * frames: the frame number on a line;
//! * UTM positions that all share one zone and hemisphere: their own coordinates (exact, the
//!   planar distance *is* [`Position::distance`] there);
//! * anything else (lat/lon, or UTM from several zones): every point is projected into one
//!   transverse Mercator plane centred on the data, the radius is inflated by the worst scale
//!   factor and the sphere/ellipsoid difference so that no true neighbour is lost, and
//!   candidates are then filtered with the exact
//!   [`Position::distance`]. Data spread over more than [`MAX_PLANE_SPAN_DEG`] of longitude
//!   (continental or global sets) skip the plane and use a latitude sweep instead, still exact.

use rayon::prelude::*;

use crate::error::GeoError;
use crate::index::GridIndex;
use crate::position::Position;
use crate::utm::{to_utm_in_zone, UtmZone, UTM_K0, WGS84_A, WGS84_F};

/// Widest longitude half-span (degrees from the chosen central meridian) projected into one plane.
pub const MAX_PLANE_SPAN_DEG: f64 = 20.0;

/// For each query, the sorted indices of the database positions at distance <= `radius`
/// (metres for geographic positions, frames for frame indices), by [`Position::distance`].
pub fn within_radius(db: &[Position], queries: &[Position], radius: f64) -> Result<Vec<Vec<usize>>, GeoError> {
    RadiusSearch::new(db, queries)?.within(radius)
}

/// How the points were put into a plane.
#[derive(Debug, Clone, Copy)]
enum Plane {
    /// Frames on a line, or UTM of a single zone: planar distance is exact.
    Exact,
    /// Projected into one transverse Mercator plane; search radii are multiplied by `inflate`
    /// and candidates re-checked with the exact distance.
    Projected { inflate: f64 },
    /// Too spread out for one plane: latitude sweep.
    Sweep,
}

/// Database and query positions prepared once (validated, converted, projected) so that
/// several radii can be searched without redoing that work.
pub struct RadiusSearch<'a> {
    db: &'a [Position],
    queries: &'a [Position],
    plane: Plane,
    db_pts: Vec<[f64; 2]>,
    q_pts: Vec<[f64; 2]>,
    db_ll: Vec<(f64, f64)>,
    q_ll: Vec<(f64, f64)>,
}

impl<'a> RadiusSearch<'a> {
    /// Validate and prepare. Frames and geographic positions cannot be mixed.
    pub fn new(db: &'a [Position], queries: &'a [Position]) -> Result<Self, GeoError> {
        for p in db.iter().chain(queries) {
            p.validate()?;
        }
        let mut s = Self {
            db,
            queries,
            plane: Plane::Exact,
            db_pts: Vec::new(),
            q_pts: Vec::new(),
            db_ll: Vec::new(),
            q_ll: Vec::new(),
        };
        let frames = db.iter().chain(queries).filter(|p| !p.is_geographic()).count();
        if frames == db.len() + queries.len() {
            let pt = |p: &Position| match p {
                Position::Frame(f) => [*f as f64, 0.0],
                _ => unreachable!("all frames"),
            };
            (s.db_pts, s.q_pts) = (db.iter().map(pt).collect(), queries.iter().map(pt).collect());
            return Ok(s);
        }
        if frames > 0 {
            return Err(GeoError::FrameVsGeo);
        }
        if common_zone(db, queries).is_some() {
            let pt = |p: &Position| match p {
                Position::Utm { east, north, .. } => [*east, *north],
                _ => unreachable!("all UTM"),
            };
            (s.db_pts, s.q_pts) = (db.iter().map(pt).collect(), queries.iter().map(pt).collect());
            return Ok(s);
        }
        s.db_ll = to_latlon_all(db)?;
        s.q_ll = to_latlon_all(queries)?;
        let Some(zone) = plane_for(&s.db_ll, &s.q_ll) else {
            s.plane = Plane::Sweep;
            return Ok(s);
        };
        let proj = |ll: &[(f64, f64)]| -> Result<Vec<[f64; 2]>, GeoError> {
            ll.par_iter().map(|&(lat, lon)| to_utm_in_zone(lat, lon, zone).map(|u| [u.easting, u.northing])).collect()
        };
        (s.db_pts, s.q_pts) = (proj(&s.db_ll)?, proj(&s.q_ll)?);
        let max_dx = s.db_pts.iter().chain(&s.q_pts).map(|p| (p[0] - 500_000.0).abs()).fold(0.0, f64::max);
        // The plane preserves ellipsoidal distances times the scale k = k0 cosh(x / (k0 R)),
        // while the exact distance is measured on the mean sphere, whose radius exceeds the
        // smallest ellipsoidal radius of curvature a(1 - e^2) by up to 0.56 %. Inflating by both
        // (plus 0.1 %) makes the plane search a superset of the true neighbours.
        let e2 = WGS84_F * (2.0 - WGS84_F);
        let m_min = WGS84_A * (1.0 - e2);
        let b = WGS84_A * (1.0 - WGS84_F);
        let k_max = UTM_K0 * (max_dx / (UTM_K0 * b)).cosh();
        let inflate = k_max.max(1.0) * (crate::EARTH_MEAN_RADIUS_M / m_min) * 1.001;
        s.plane = Plane::Projected { inflate };
        Ok(s)
    }

    /// For each query, the sorted database indices within `radius`.
    pub fn within(&self, radius: f64) -> Result<Vec<Vec<usize>>, GeoError> {
        if !(radius.is_finite() && radius >= 0.0) {
            return Err(GeoError::InvalidRadius(radius));
        }
        let exact =
            |qi: usize, di: usize| exact_distance(&self.queries[qi], &self.db[di], self.q_ll[qi], self.db_ll[di]);
        Ok(match self.plane {
            Plane::Exact => planar(&self.db_pts, &self.q_pts, radius, None),
            Plane::Projected { inflate } => {
                planar(&self.db_pts, &self.q_pts, radius * inflate + 1e-3, Some((radius, &exact)))
            }
            Plane::Sweep => latitude_sweep(&self.db_ll, &self.q_ll, radius, &exact),
        })
    }
}

type Exact<'a> = &'a (dyn Fn(usize, usize) -> f64 + Sync);

/// Grid search in a plane; with `refine`, candidates are re-checked with the exact distance.
fn planar(db: &[[f64; 2]], q: &[[f64; 2]], search: f64, refine: Option<(f64, Exact)>) -> Vec<Vec<usize>> {
    let cell = if search > 0.0 { search } else { 1.0 };
    let index = GridIndex::new(db.to_vec(), cell).expect("positions validated above");
    q.par_iter()
        .enumerate()
        .map(|(qi, p)| {
            let mut out = Vec::new();
            index.within(*p, search, &mut out);
            if let Some((r, exact)) = refine {
                out.retain(|&di| exact(qi, di) <= r);
            }
            out
        })
        .collect()
}

/// Exact search for widely spread data: binary search the latitude band of each query in a
/// latitude-sorted database, then check the exact distance.
fn latitude_sweep(db: &[(f64, f64)], q: &[(f64, f64)], radius: f64, exact: Exact) -> Vec<Vec<usize>> {
    let mut order: Vec<usize> = (0..db.len()).collect();
    order.sort_by(|&a, &b| db[a].0.total_cmp(&db[b].0));
    let lats: Vec<f64> = order.iter().map(|&i| db[i].0).collect();
    // Angular radius in degrees on the sphere, padded for rounding.
    let dlat = (radius / crate::EARTH_MEAN_RADIUS_M).to_degrees() * 1.000_001 + 1e-9;
    q.par_iter()
        .enumerate()
        .map(|(qi, &(lat, _))| {
            let lo = lats.partition_point(|&l| l < lat - dlat);
            let hi = lats.partition_point(|&l| l <= lat + dlat);
            let mut out: Vec<usize> = order[lo..hi].iter().copied().filter(|&di| exact(qi, di) <= radius).collect();
            out.sort_unstable();
            out
        })
        .collect()
}

/// [`Position::distance`] with the lat/lon conversion already done.
fn exact_distance(a: &Position, b: &Position, all: (f64, f64), bll: (f64, f64)) -> f64 {
    match (a, b) {
        (
            Position::Utm { east: e1, north: n1, zone: z1, north_hemisphere: h1 },
            Position::Utm { east: e2, north: n2, zone: z2, north_hemisphere: h2 },
        ) if z1 == z2 && h1 == h2 => (e1 - e2).hypot(n1 - n2),
        _ => crate::haversine(all.0, all.1, bll.0, bll.1),
    }
}

fn common_zone(db: &[Position], q: &[Position]) -> Option<UtmZone> {
    let mut it = db.iter().chain(q).map(Position::utm_zone);
    let first = it.next()??;
    it.all(|z| z == Some(first)).then_some(first)
}

fn to_latlon_all(ps: &[Position]) -> Result<Vec<(f64, f64)>, GeoError> {
    ps.par_iter().map(Position::to_latlon).collect()
}

/// The zone whose central meridian is nearest the data's mean longitude, if every point lies
/// within [`MAX_PLANE_SPAN_DEG`] of it.
fn plane_for(db: &[(f64, f64)], q: &[(f64, f64)]) -> Option<UtmZone> {
    let (mut sx, mut sy) = (0.0, 0.0);
    for &(_, lon) in db.iter().chain(q) {
        sx += lon.to_radians().cos();
        sy += lon.to_radians().sin();
    }
    let mean_lon = sy.atan2(sx).to_degrees();
    let number = (((mean_lon + 180.0) / 6.0).floor() as i64 + 1).clamp(1, 60) as u8;
    let zone = UtmZone { number, north: true };
    let cm = zone.central_meridian_deg();
    let fits = db.iter().chain(q).all(|&(lat, lon)| {
        let d = (lon - cm + 540.0).rem_euclid(360.0) - 180.0;
        d.abs() <= MAX_PLANE_SPAN_DEG && lat.abs() <= 85.0
    });
    fits.then_some(zone)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(db: &[Position], q: &[Position], r: f64) -> Vec<Vec<usize>> {
        q.iter().map(|a| (0..db.len()).filter(|&i| a.distance(&db[i]).unwrap() <= r).collect()).collect()
    }

    /// Compare with brute force, reporting only the first differing query.
    fn check(db: &[Position], q: &[Position], r: f64) {
        let got = within_radius(db, q, r).unwrap();
        let want = brute(db, q, r);
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            let extra: Vec<_> =
                g.iter().filter(|d| !w.contains(d)).map(|&d| (d, q[i].distance(&db[d]).unwrap())).collect();
            let missed: Vec<_> =
                w.iter().filter(|d| !g.contains(d)).map(|&d| (d, q[i].distance(&db[d]).unwrap())).collect();
            assert!(extra.is_empty() && missed.is_empty(), "query {i} at r = {r}: extra {extra:?}, missed {missed:?}");
        }
    }

    fn cloud(n: usize, lat0: f64, lon0: f64, span_deg: f64, seed: u64) -> Vec<Position> {
        let mut s = seed;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        (0..n).map(|_| Position::LatLon { lat: lat0 + rnd() * span_deg, lon: lon0 + rnd() * span_deg }).collect()
    }

    #[test]
    fn latlon_in_a_city_matches_brute_force() {
        let db = cloud(3000, 36.35, 127.38, 0.01, 1);
        let q = cloud(200, 36.35, 127.38, 0.01, 2);
        for r in [10.0, 25.0, 50.0] {
            check(&db, &q, r);
        }
    }

    #[test]
    fn straddling_a_zone_boundary_and_mixed_forms() {
        // Points around 6 E at 48 N, half given as UTM of their own standard zone.
        let mut db = cloud(1500, 48.0, 6.0, 0.004, 3);
        for p in db.iter_mut().step_by(2) {
            let (lat, lon) = p.to_latlon().unwrap();
            let u = crate::to_utm(lat, lon).unwrap();
            *p = Position::Utm { east: u.easting, north: u.northing, zone: u.zone.number, north_hemisphere: true };
        }
        let q = cloud(100, 48.0, 6.0, 0.004, 4);
        check(&db, &q, 30.0);
    }

    #[test]
    fn global_data_uses_the_sweep() {
        let mut db = cloud(500, 10.0, 0.0, 0.002, 5);
        db.extend(cloud(500, -33.9, 151.2, 0.002, 6));
        let mut q = cloud(30, 10.0, 0.0, 0.002, 7);
        q.extend(cloud(30, -33.9, 151.2, 0.002, 8));
        check(&db, &q, 20.0);
    }

    #[test]
    fn prepared_search_reuses_work_across_radii() {
        let db = cloud(2000, 36.35, 127.38, 0.01, 9);
        let q = cloud(100, 36.35, 127.38, 0.01, 10);
        let s = RadiusSearch::new(&db, &q).unwrap();
        for r in [0.0, 10.0, 40.0] {
            assert_eq!(s.within(r).unwrap(), brute(&db, &q, r));
        }
        assert!(s.within(f64::NAN).is_err());
    }

    #[test]
    fn frames_and_errors() {
        let db: Vec<Position> = (0..10).map(Position::Frame).collect();
        let q = vec![Position::Frame(0), Position::Frame(5)];
        assert_eq!(within_radius(&db, &q, 2.0).unwrap(), vec![vec![0, 1, 2], vec![3, 4, 5, 6, 7]]);
        assert!(within_radius(&db, &[Position::LatLon { lat: 0.0, lon: 0.0 }], 2.0).is_err());
        assert!(within_radius(&db, &q, -1.0).is_err());
    }
}
