//! Great-circle distance on a spherical Earth.
//!
//! VPR ground truth thresholds (10..50 m) are far coarser than the 0.5 % difference between the
//! sphere and the ellipsoid, so the haversine formula is the conventional, reproducible choice.

/// IUGG mean Earth radius R1 = (2a + b) / 3 for WGS84, in metres.
pub const EARTH_MEAN_RADIUS_M: f64 = 6_371_008.8;

/// Great-circle distance in metres between two WGS84 points (degrees), on the mean-radius sphere.
pub fn haversine(lat1: f64, lon1: f64, lat2: f64, lon2: f64) -> f64 {
    haversine_with_radius(lat1, lon1, lat2, lon2, EARTH_MEAN_RADIUS_M)
}

/// Haversine distance on a sphere of the given radius (same unit as the result).
pub fn haversine_with_radius(lat1: f64, lon1: f64, lat2: f64, lon2: f64, radius: f64) -> f64 {
    let (p1, p2) = (lat1.to_radians(), lat2.to_radians());
    let dp = p2 - p1;
    let dl = (lon2 - lon1).to_radians();
    let h = (dp / 2.0).sin().powi(2) + p1.cos() * p2.cos() * (dl / 2.0).sin().powi(2);
    2.0 * radius * h.sqrt().min(1.0).asin()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rosetta Code "Haversine formula" task: Nashville BNA (36°7.2'N, 86°40.2'W) to Los Angeles LAX
    /// (33°56.4'N, 118°24.0'W) is 2887.2599506071106 km on a sphere of radius 6372.8 km, and
    /// 2886.444442837983 km with R = 6371 km.
    #[test]
    fn rosetta_code_bna_lax() {
        let d = haversine_with_radius(36.12, -86.67, 33.94, -118.40, 6372.8);
        assert!((d - 2_887.259_950_607_110_6).abs() < 1e-9, "{d}");
        let d = haversine_with_radius(36.12, -86.67, 33.94, -118.40, 6371.0);
        assert!((d - 2_886.444_442_837_983).abs() < 1e-9, "{d}");
    }

    #[test]
    fn simple_arcs() {
        let one_deg = EARTH_MEAN_RADIUS_M * std::f64::consts::PI / 180.0; // 111 195.08 m
        assert!((haversine(0.0, 0.0, 1.0, 0.0) - one_deg).abs() < 1e-6);
        assert!((haversine(0.0, 0.0, 0.0, 1.0) - one_deg).abs() < 1e-6);
        assert!((haversine(60.0, 10.0, 60.0, 11.0) - one_deg * 0.5).abs() < 1.0);
        assert!((haversine(0.0, 179.5, 0.0, -179.5) - one_deg).abs() < 1e-6, "across the antimeridian");
        let half = EARTH_MEAN_RADIUS_M * std::f64::consts::PI;
        assert!((haversine(0.0, 0.0, 0.0, 180.0) - half).abs() < 1e-6, "antipodes");
        assert_eq!(haversine(36.3, 127.4, 36.3, 127.4), 0.0);
    }
}
