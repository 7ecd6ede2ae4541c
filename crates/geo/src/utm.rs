//! WGS84 latitude/longitude <-> Universal Transverse Mercator.
//!
//! Uses the Krüger series to sixth order in the third flattening `n`, in the form given by
//! C. F. F. Karney, "Transverse Mercator with an accuracy of a few nanometers", J. Geodesy 85 (2011).
//! Within a zone (and several degrees beyond it) the truncation error is a few nanometres, so the
//! round trip and the published reference points agree far below a millimetre. The classic USGS
//! (Snyder) power series is avoided because its error grows quickly away from the central meridian,
//! which matters for the widened Norway/Svalbard zones.

use crate::error::GeoError;
use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis in metres.
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// UTM central scale factor.
pub const UTM_K0: f64 = 0.9996;
const FALSE_EASTING: f64 = 500_000.0;
const FALSE_NORTHING_SOUTH: f64 = 10_000_000.0;

/// A UTM zone: number 1..=60 and hemisphere. Latitude bands are not part of the zone: they are
/// a labelling convenience (see [`band_letter`]) and do not change the projection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct UtmZone {
    pub number: u8,
    pub north: bool,
}

impl UtmZone {
    /// Validated constructor.
    pub fn new(number: u8, north: bool) -> Result<Self, GeoError> {
        if !(1..=60).contains(&number) {
            return Err(GeoError::InvalidZone(number));
        }
        Ok(Self { number, north })
    }

    /// Longitude of the central meridian in degrees.
    pub fn central_meridian_deg(self) -> f64 {
        f64::from(self.number) * 6.0 - 183.0
    }
}

/// A projected UTM coordinate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Utm {
    pub easting: f64,
    pub northing: f64,
    pub zone: UtmZone,
}

/// Series coefficients derived once from the ellipsoid.
struct Series {
    /// Rectifying radius times k0.
    k0_a: f64,
    /// First eccentricity.
    e: f64,
    alpha: [f64; 6],
    beta: [f64; 6],
}

fn series() -> &'static Series {
    static S: std::sync::OnceLock<Series> = std::sync::OnceLock::new();
    S.get_or_init(|| {
        let f = WGS84_F;
        let n = f / (2.0 - f);
        let (n2, n3) = (n * n, n * n * n);
        let (n4, n5, n6) = (n2 * n2, n2 * n3, n3 * n3);
        let a_rect = WGS84_A / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0);
        let alpha = [
            n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0 - 127.0 * n5 / 288.0 + 7891.0 * n6 / 37800.0,
            13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0 + 281.0 * n5 / 630.0
                - 1_983_433.0 * n6 / 1_935_360.0,
            61.0 * n3 / 240.0 - 103.0 * n4 / 140.0 + 15061.0 * n5 / 26880.0 + 167_603.0 * n6 / 181_440.0,
            49561.0 * n4 / 161_280.0 - 179.0 * n5 / 168.0 + 6_601_661.0 * n6 / 7_257_600.0,
            34729.0 * n5 / 80640.0 - 3_418_889.0 * n6 / 1_995_840.0,
            212_378_941.0 * n6 / 319_334_400.0,
        ];
        let beta = [
            n / 2.0 - 2.0 * n2 / 3.0 + 37.0 * n3 / 96.0 - n4 / 360.0 - 81.0 * n5 / 512.0 + 96199.0 * n6 / 604_800.0,
            n2 / 48.0 + n3 / 15.0 - 437.0 * n4 / 1440.0 + 46.0 * n5 / 105.0 - 1_118_711.0 * n6 / 3_870_720.0,
            17.0 * n3 / 480.0 - 37.0 * n4 / 840.0 - 209.0 * n5 / 4480.0 + 5569.0 * n6 / 90720.0,
            4397.0 * n4 / 161_280.0 - 11.0 * n5 / 504.0 - 830_251.0 * n6 / 7_257_600.0,
            4583.0 * n5 / 161_280.0 - 108_847.0 * n6 / 3_991_680.0,
            20_648_693.0 * n6 / 638_668_800.0,
        ];
        Series { k0_a: UTM_K0 * a_rect, e: (f * (2.0 - f)).sqrt(), alpha, beta }
    })
}

/// tau' (tangent of the conformal latitude) from tau (tangent of the geographic latitude).
fn taup(tau: f64, e: f64) -> f64 {
    let tau1 = tau.hypot(1.0);
    let sig = (e * (e * tau / tau1).atanh()).sinh();
    tau * sig.hypot(1.0) - sig * tau1
}

/// Inverse of [`taup`] by Newton's method (Karney 2011, eqs. 19-21); converges in 2-3 steps.
fn tau_from_taup(taup_v: f64, e: f64) -> f64 {
    let e2m = 1.0 - e * e;
    let mut tau = taup_v / e2m;
    for _ in 0..10 {
        let tp = taup(tau, e);
        let dtau = (taup_v - tp) * (1.0 + e2m * tau * tau) / (e2m * tau.hypot(1.0) * tp.hypot(1.0));
        tau += dtau;
        if dtau.abs() <= 1e-14 * tau.abs().max(1.0) {
            break;
        }
    }
    tau
}

/// `sum_j c[j] * sin(2 (j+1) zeta)` for complex `zeta = xi + i eta`, by Clenshaw summation
/// (Karney 2011, sec. 7): four transcendental calls instead of four per term.
fn sin_series(c: &[f64; 6], xi: f64, eta: f64) -> (f64, f64) {
    let (s2, c2) = (2.0 * xi).sin_cos();
    let (sh2, ch2) = ((2.0 * eta).sinh(), (2.0 * eta).cosh());
    // sin(2 zeta) and 2 cos(2 zeta) as complex numbers (re, im).
    let sin2 = (s2 * ch2, c2 * sh2);
    let two_cos2 = (2.0 * c2 * ch2, -2.0 * s2 * sh2);
    let mul = |a: (f64, f64), b: (f64, f64)| (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0);
    let (mut y1, mut y2) = ((0.0, 0.0), (0.0, 0.0));
    for &ck in c.iter().rev() {
        let t = mul(two_cos2, y1);
        let y0 = (ck + t.0 - y2.0, t.1 - y2.1);
        y2 = y1;
        y1 = y0;
    }
    mul(y1, sin2)
}

fn check_latlon(lat: f64, lon: f64) -> Result<(), GeoError> {
    if !lat.is_finite() || !lon.is_finite() || lat.abs() > 90.0 || lon.abs() > 180.0 {
        return Err(GeoError::InvalidLatLon { lat, lon });
    }
    Ok(())
}

/// The standard UTM zone number of a point, including the Norway (32V widened to 3..12 E) and
/// Svalbard (31X, 33X, 35X, 37X) exceptions. Longitude 180 belongs to zone 60.
pub fn zone_number(lat: f64, lon: f64) -> Result<u8, GeoError> {
    check_latlon(lat, lon)?;
    if (56.0..64.0).contains(&lat) && (3.0..12.0).contains(&lon) {
        return Ok(32);
    }
    if (72.0..=84.0).contains(&lat) && (0.0..42.0).contains(&lon) {
        return Ok(match lon {
            l if l < 9.0 => 31,
            l if l < 21.0 => 33,
            l if l < 33.0 => 35,
            _ => 37,
        });
    }
    let z = ((lon + 180.0) / 6.0).floor() as i64 + 1;
    Ok(z.clamp(1, 60) as u8)
}

/// The standard zone (number and hemisphere) of a point. Latitudes outside UTM's -80..84 range are
/// rejected because UPS, not UTM, covers the poles.
pub fn zone_of(lat: f64, lon: f64) -> Result<UtmZone, GeoError> {
    check_latlon(lat, lon)?;
    if !(-80.0..=84.0).contains(&lat) {
        return Err(GeoError::OutsideUtm { lat });
    }
    Ok(UtmZone { number: zone_number(lat, lon)?, north: lat >= 0.0 })
}

/// MGRS/UTM latitude band letter (C..X without I and O; X spans 72..84).
pub fn band_letter(lat: f64) -> Option<char> {
    if !(-80.0..=84.0).contains(&lat) {
        return None;
    }
    const BANDS: &[u8] = b"CDEFGHJKLMNPQRSTUVWX";
    let i = (((lat + 80.0) / 8.0).floor() as usize).min(BANDS.len() - 1);
    Some(BANDS[i] as char)
}

/// Hemisphere implied by a latitude band letter (N..X north, C..M south).
pub fn band_is_north(band: char) -> Option<bool> {
    let b = band.to_ascii_uppercase();
    match b {
        'C'..='H' | 'J'..='M' => Some(false),
        'N' | 'P'..='X' => Some(true),
        _ => None,
    }
}

/// Project WGS84 lat/lon (degrees) into the standard UTM zone of the point.
pub fn to_utm(lat: f64, lon: f64) -> Result<Utm, GeoError> {
    let zone = zone_of(lat, lon)?;
    to_utm_in_zone(lat, lon, zone)
}

/// Project into a chosen zone, even outside its nominal 6 degree strip (useful to put a dataset
/// that straddles a zone boundary into one plane). Accuracy stays sub-millimetre for points within
/// a few degrees of the central meridian; the point must not be 90 degrees or more from it.
pub fn to_utm_in_zone(lat: f64, lon: f64, zone: UtmZone) -> Result<Utm, GeoError> {
    check_latlon(lat, lon)?;
    let s = series();
    let mut dlon = lon - zone.central_meridian_deg();
    dlon = (dlon + 540.0).rem_euclid(360.0) - 180.0;
    if dlon.abs() >= 89.0 {
        return Err(GeoError::TooFarFromZone { lon, zone: zone.number });
    }
    let lam = dlon.to_radians();
    let phi = lat.to_radians();
    let tp = taup(phi.tan(), s.e);
    let xip = tp.atan2(lam.cos());
    let etap = (lam.sin() / tp.hypot(lam.cos())).asinh();
    let (dxi, deta) = sin_series(&s.alpha, xip, etap);
    let (xi, eta) = (xip + dxi, etap + deta);
    let easting = FALSE_EASTING + s.k0_a * eta;
    let mut northing = s.k0_a * xi;
    if !zone.north {
        northing += FALSE_NORTHING_SOUTH;
    }
    Ok(Utm { easting, northing, zone })
}

/// Inverse projection: UTM -> WGS84 (lat, lon) in degrees, longitude normalised to [-180, 180).
pub fn from_utm(utm: Utm) -> Result<(f64, f64), GeoError> {
    if !utm.easting.is_finite() || !utm.northing.is_finite() {
        return Err(GeoError::InvalidUtm { easting: utm.easting, northing: utm.northing });
    }
    UtmZone::new(utm.zone.number, utm.zone.north)?;
    let s = series();
    let y = if utm.zone.north { utm.northing } else { utm.northing - FALSE_NORTHING_SOUTH };
    let xi = y / s.k0_a;
    let eta = (utm.easting - FALSE_EASTING) / s.k0_a;
    let (dxi, deta) = sin_series(&s.beta, xi, eta);
    let (xip, etap) = (xi - dxi, eta - deta);
    let tp = xip.sin() / etap.sinh().hypot(xip.cos());
    let lam = etap.sinh().atan2(xip.cos());
    let lat = tau_from_taup(tp, s.e).atan().to_degrees();
    let lon = utm.zone.central_meridian_deg() + lam.to_degrees();
    let lon = (lon + 540.0).rem_euclid(360.0) - 180.0;
    Ok((lat, lon))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn z(n: u8, north: bool) -> UtmZone {
        UtmZone::new(n, north).unwrap()
    }

    /// GeographicLib's GeoConvert manual: `echo 33.3 44.4 | GeoConvert -u` -> `38n 444140.54 3684706.36`.
    #[test]
    fn geoconvert_reference_point() {
        let u = to_utm(33.3, 44.4).unwrap();
        assert_eq!(u.zone, z(38, true));
        assert!((u.easting - 444_140.54).abs() < 0.006, "{u:?}");
        assert!((u.northing - 3_684_706.36).abs() < 0.006, "{u:?}");
    }

    /// Wikipedia, "Universal Transverse Mercator coordinate system": the CN Tower at
    /// 43°38'33.24"N 79°23'13.7"W is at 17T 630084 m E, 4833438 m N. Grid references truncate
    /// (never round) to the stated precision, so the exact values lie in [ref, ref + 1).
    #[test]
    fn cn_tower_reference_point() {
        let lat = 43.0 + 38.0 / 60.0 + 33.24 / 3600.0;
        let lon = -(79.0 + 23.0 / 60.0 + 13.7 / 3600.0);
        let u = to_utm(lat, lon).unwrap();
        assert_eq!(u.zone, z(17, true));
        assert_eq!(band_letter(lat), Some('T'));
        assert_eq!((u.easting.floor(), u.northing.floor()), (630_084.0, 4_833_438.0), "{u:?}");
    }

    /// On the central meridian the northing is k0 times the meridian arc; the WGS84 arc from the
    /// equator to 45° is 4 984 944.378 m, and the equator itself maps to (500000, 0).
    #[test]
    fn central_meridian_values() {
        let u = to_utm(0.0, 3.0).unwrap();
        assert!((u.easting - 500_000.0).abs() < 1e-9 && u.northing.abs() < 1e-9);
        let u = to_utm(45.0, 9.0).unwrap();
        assert!((u.easting - 500_000.0).abs() < 1e-6);
        assert!((u.northing - 0.9996 * 4_984_944.378).abs() < 0.002, "{u:?}");
        let s = to_utm(-45.0, 9.0).unwrap();
        assert!(!s.zone.north);
        assert!((s.northing - (10_000_000.0 - 0.9996 * 4_984_944.378)).abs() < 0.002);
    }

    #[test]
    fn zone_rules_and_exceptions() {
        assert_eq!(zone_number(40.44, -79.99).unwrap(), 17); // Pittsburgh
        assert_eq!(zone_number(35.68, 139.76).unwrap(), 54); // Tokyo
        assert_eq!(zone_number(36.35, 127.38).unwrap(), 52); // Daejeon
        assert_eq!(zone_number(0.0, -180.0).unwrap(), 1);
        assert_eq!(zone_number(0.0, 180.0).unwrap(), 60);
        assert_eq!(zone_number(0.0, 5.999).unwrap(), 31);
        assert_eq!(zone_number(0.0, 6.0).unwrap(), 32);
        // Norway: 32V covers 3..12 E between 56 and 64 N.
        assert_eq!(zone_number(60.0, 4.0).unwrap(), 32);
        assert_eq!(zone_number(60.0, 2.9).unwrap(), 31);
        assert_eq!(zone_number(64.0, 4.0).unwrap(), 31);
        // Svalbard.
        assert_eq!(zone_number(78.0, 8.9).unwrap(), 31);
        assert_eq!(zone_number(78.0, 15.0).unwrap(), 33);
        assert_eq!(zone_number(78.0, 25.0).unwrap(), 35);
        assert_eq!(zone_number(78.0, 40.0).unwrap(), 37);
        assert_eq!(zone_number(78.0, 42.0).unwrap(), 38);
        assert_eq!(zone_number(71.9, 15.0).unwrap(), 33);
        assert!(zone_of(85.0, 0.0).is_err());
        assert!(zone_of(f64::NAN, 0.0).is_err());
        assert!(UtmZone::new(0, true).is_err() && UtmZone::new(61, true).is_err());
        assert_eq!(band_letter(-80.0), Some('C'));
        assert_eq!(band_letter(84.0), Some('X'));
        assert_eq!(band_letter(0.0), Some('N'));
        assert_eq!(band_is_north('S'), Some(true));
        assert_eq!(band_is_north('M'), Some(false));
        assert_eq!(band_is_north('O'), None);
    }

    #[test]
    fn round_trip_is_sub_millimetre() {
        let mut worst: f64 = 0.0;
        for lat_i in -79..=83 {
            for lon_i in (-180..180).step_by(7) {
                let (lat, lon) = (lat_i as f64 + 0.37, lon_i as f64 + 0.61);
                let u = to_utm(lat, lon).unwrap();
                let (lat2, lon2) = from_utm(u).unwrap();
                // Compare in metres on the ground.
                let d = crate::haversine(lat, lon, lat2, lon2);
                worst = worst.max(d);
                let u2 = to_utm(lat2, lon2).unwrap();
                worst = worst.max((u.easting - u2.easting).hypot(u.northing - u2.northing));
            }
        }
        assert!(worst < 1e-6, "worst round-trip error {worst} m");
    }

    #[test]
    fn forced_zone_round_trip_outside_strip() {
        // Norway's widened zone 32V reaches 3 E, 6 degrees west of 32's central meridian (9 E).
        let zone = z(32, true);
        for &(lat, lon) in &[(60.0, 3.0), (63.9, 3.1), (56.1, 11.9)] {
            let u = to_utm_in_zone(lat, lon, zone).unwrap();
            let (lat2, lon2) = from_utm(u).unwrap();
            assert!(crate::haversine(lat, lon, lat2, lon2) < 1e-6, "{lat},{lon}");
        }
        assert!(to_utm_in_zone(0.0, 100.0, zone).is_err());
    }
}
