//! Errors of the geodesy layer. Every variant names the offending value so that an importer can
//! wrap it with the file and line it came from.

/// What can go wrong converting or comparing positions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GeoError {
    #[error("invalid latitude/longitude ({lat}, {lon})")]
    InvalidLatLon { lat: f64, lon: f64 },
    #[error("latitude {lat} is outside UTM's range -80..84 (polar areas use UPS)")]
    OutsideUtm { lat: f64 },
    #[error("invalid UTM zone number {0} (expected 1..=60)")]
    InvalidZone(u8),
    #[error("invalid UTM coordinate ({easting}, {northing})")]
    InvalidUtm { easting: f64, northing: f64 },
    #[error("longitude {lon} is too far from the central meridian of zone {zone} to project")]
    TooFarFromZone { lon: f64, zone: u8 },
    #[error("cannot compare a frame index with a geographic position")]
    FrameVsGeo,
    #[error("invalid search radius {0}")]
    InvalidRadius(f64),
}
