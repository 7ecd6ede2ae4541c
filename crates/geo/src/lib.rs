//! Geodesy for visual place recognition: converting between the coordinate forms datasets use
//! (WGS84 lat/lon, UTM, frame indices), measuring distances between them, and finding every
//! database image within D metres of a query, which is what ground truth "correct at D" means.

pub mod distance;
pub mod error;
pub mod estimate;
pub mod index;
pub mod position;
pub mod radius;
pub mod utm;

pub use distance::{haversine, haversine_with_radius, EARTH_MEAN_RADIUS_M};
pub use error::GeoError;
pub use estimate::{estimate_position, Candidate, Estimate, EstimateConfig};
pub use index::GridIndex;
pub use position::Position;
pub use radius::{within_radius, RadiusSearch};
pub use utm::{band_is_north, band_letter, from_utm, to_utm, to_utm_in_zone, zone_number, zone_of, Utm, UtmZone};
