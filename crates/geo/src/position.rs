//! Where an image was taken, in whichever form its dataset records it.

use crate::error::GeoError;
use crate::utm::{from_utm, Utm, UtmZone};
use serde::{Deserialize, Serialize};

/// A dataset position. Sequence datasets without GPS (Nordland frames, Gardens Point, Corridor)
/// only know the frame index, and their "distance" is a frame count, never metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Position {
    /// WGS84 degrees.
    LatLon { lat: f64, lon: f64 },
    /// UTM metres in a given zone and hemisphere.
    Utm { east: f64, north: f64, zone: u8, north_hemisphere: bool },
    /// Index of the frame in a traverse.
    Frame(i64),
}

impl Position {
    /// True for positions measured in metres on the Earth (lat/lon or UTM).
    pub fn is_geographic(&self) -> bool {
        !matches!(self, Position::Frame(_))
    }

    /// Check that the numbers describe a real place (finite, in range, valid zone).
    pub fn validate(&self) -> Result<(), GeoError> {
        match *self {
            Position::LatLon { lat, lon } => {
                if !lat.is_finite() || !lon.is_finite() || lat.abs() > 90.0 || lon.abs() > 180.0 {
                    return Err(GeoError::InvalidLatLon { lat, lon });
                }
                Ok(())
            }
            Position::Utm { east, north, zone, .. } => {
                UtmZone::new(zone, true)?;
                if !east.is_finite() || !north.is_finite() {
                    return Err(GeoError::InvalidUtm { easting: east, northing: north });
                }
                Ok(())
            }
            Position::Frame(_) => Ok(()),
        }
    }

    /// WGS84 (lat, lon) in degrees; an error for frame indices.
    pub fn to_latlon(&self) -> Result<(f64, f64), GeoError> {
        match *self {
            Position::LatLon { lat, lon } => {
                self.validate()?;
                Ok((lat, lon))
            }
            Position::Utm { east, north, zone, north_hemisphere } => {
                from_utm(Utm { easting: east, northing: north, zone: UtmZone::new(zone, north_hemisphere)? })
            }
            Position::Frame(_) => Err(GeoError::FrameVsGeo),
        }
    }

    /// The UTM zone key `(number, north)` if this is a UTM position.
    pub fn utm_zone(&self) -> Option<UtmZone> {
        match *self {
            Position::Utm { zone, north_hemisphere, .. } => Some(UtmZone { number: zone, north: north_hemisphere }),
            _ => None,
        }
    }

    /// Distance to `other`: planar metres for two UTM positions of the same zone and hemisphere
    /// (what Patch-NetVLAD and NetVLAD use for their 25 m criterion), frame count for two frames,
    /// and otherwise the haversine distance after converting both to lat/lon. UTM coordinates of
    /// different zones are never subtracted: their planes are unrelated.
    pub fn distance(&self, other: &Position) -> Result<f64, GeoError> {
        match (*self, *other) {
            (Position::Frame(a), Position::Frame(b)) => Ok((a - b).unsigned_abs() as f64),
            (Position::Frame(_), _) | (_, Position::Frame(_)) => Err(GeoError::FrameVsGeo),
            (
                Position::Utm { east: e1, north: n1, zone: z1, north_hemisphere: h1 },
                Position::Utm { east: e2, north: n2, zone: z2, north_hemisphere: h2 },
            ) if z1 == z2 && h1 == h2 => {
                self.validate()?;
                other.validate()?;
                Ok((e1 - e2).hypot(n1 - n2))
            }
            _ => {
                let (la1, lo1) = self.to_latlon()?;
                let (la2, lo2) = other.to_latlon()?;
                Ok(crate::haversine(la1, lo1, la2, lo2))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::utm::to_utm;

    fn utm_pos(lat: f64, lon: f64) -> Position {
        let u = to_utm(lat, lon).unwrap();
        Position::Utm { east: u.easting, north: u.northing, zone: u.zone.number, north_hemisphere: u.zone.north }
    }

    #[test]
    fn same_zone_is_planar() {
        let a = Position::Utm { east: 584_744.0, north: 4_476_709.0, zone: 17, north_hemisphere: true };
        let b = Position::Utm { east: 584_747.0, north: 4_476_713.0, zone: 17, north_hemisphere: true };
        assert_eq!(a.distance(&b).unwrap(), 5.0);
    }

    #[test]
    fn across_zones_uses_latlon() {
        // Two points 100 m apart on either side of the 6 E zone boundary (zones 31 and 32).
        let lat: f64 = 48.0;
        let dlon = 100.0 / (crate::EARTH_MEAN_RADIUS_M * lat.to_radians().cos()) * 180.0 / std::f64::consts::PI;
        let a = utm_pos(lat, 6.0 - dlon / 2.0);
        let b = utm_pos(lat, 6.0 + dlon / 2.0);
        assert_ne!(a.utm_zone(), b.utm_zone());
        let d = a.distance(&b).unwrap();
        assert!((d - 100.0).abs() < 1e-3, "{d}");
        // Naively subtracting the two zones' coordinates would be off by hundreds of kilometres.
        if let (Position::Utm { east: e1, .. }, Position::Utm { east: e2, .. }) = (a, b) {
            assert!((e1 - e2).abs() > 100_000.0);
        }
        let ll = Position::LatLon { lat, lon: 6.0 + dlon / 2.0 };
        assert!((a.distance(&ll).unwrap() - 100.0).abs() < 1e-3);
    }

    #[test]
    fn frames_and_errors() {
        assert_eq!(Position::Frame(3).distance(&Position::Frame(-2)).unwrap(), 5.0);
        assert!(Position::Frame(3).distance(&Position::LatLon { lat: 0.0, lon: 0.0 }).is_err());
        assert!(Position::LatLon { lat: 91.0, lon: 0.0 }.validate().is_err());
        assert!(Position::Utm { east: 1.0, north: 1.0, zone: 0, north_hemisphere: true }.validate().is_err());
    }

    #[test]
    fn serde_round_trip() {
        let ps = vec![
            Position::LatLon { lat: 36.3, lon: 127.4 },
            Position::Utm { east: 1.5, north: 2.5, zone: 17, north_hemisphere: true },
            Position::Frame(7),
        ];
        let js = serde_json::to_string(&ps).unwrap();
        assert_eq!(
            js,
            r#"[{"lat_lon":{"lat":36.3,"lon":127.4}},{"utm":{"east":1.5,"north":2.5,"zone":17,"north_hemisphere":true}},{"frame":7}]"#
        );
        assert_eq!(serde_json::from_str::<Vec<Position>>(&js).unwrap(), ps);
    }
}
