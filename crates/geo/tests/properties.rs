//! Property tests of the geodesy core: for random inputs (proptest, fixed case counts), the
//! UTM projection inverts, the two distances agree, and the position estimate depends on the
//! matches, not on their order or on where on a parallel they lie.

use proptest::prelude::*;
use vpr_geo::{estimate_position, from_utm, haversine, to_utm, to_utm_in_zone, zone_of, Candidate, EstimateConfig, UtmZone};

/// `cases` cases from a fixed seed, so a run in CI is the same run everywhere (`PROPTEST_RNG_SEED=N`
/// draws another sample); no failure files are written into the source tree.
fn config(cases: u32) -> ProptestConfig {
    let mut c = ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() };
    if std::env::var_os("PROPTEST_RNG_SEED").is_none() {
        c.rng_seed = proptest::test_runner::RngSeed::Fixed(0x5eed_2026);
    }
    c
}


/// Latitudes UTM covers (80 S to 84 N).
fn lat() -> impl Strategy<Value = f64> {
    -79.9f64..83.9
}

fn lon() -> impl Strategy<Value = f64> {
    -179.99f64..179.99
}

proptest! {
    #![proptest_config(config(2000))]

    /// WGS84 -> UTM -> WGS84 returns the point to a micrometre (1e-11 degrees).
    #[test]
    fn utm_round_trip(la in lat(), lo in lon()) {
        let u = to_utm(la, lo).unwrap();
        let (la2, lo2) = from_utm(u).unwrap();
        prop_assert!((la2 - la).abs() < 1e-11, "{la} -> {la2}");
        let dlon = (lo2 - lo + 540.0).rem_euclid(360.0) - 180.0;
        prop_assert!((dlon * la.to_radians().cos()).abs() < 1e-11, "{lo} -> {lo2}");
    }

    /// Projected into the neighbouring zone (up to 3 degrees past its edge, as a city on a zone
    /// border is), the point still comes back to a millimetre.
    #[test]
    fn utm_round_trip_in_a_neighbouring_zone(la in -70.0f64..70.0, lo in lon(), east in any::<bool>()) {
        let home = zone_of(la, lo).unwrap();
        let n = if east { home.number % 60 + 1 } else { (home.number + 58) % 60 + 1 };
        let zone = UtmZone::new(n, la >= 0.0).unwrap();
        let u = to_utm_in_zone(la, lo, zone).unwrap();
        let (la2, lo2) = from_utm(u).unwrap();
        let dlon = (lo2 - lo + 540.0).rem_euclid(360.0) - 180.0;
        prop_assert!((la2 - la).abs() < 1e-8 && (dlon * la.to_radians().cos()).abs() < 1e-8, "{la},{lo} in zone {n}: {la2},{lo2}");
    }

    /// Within a kilometre, the UTM grid distance and the great-circle distance agree to 0.7 %:
    /// the sphere differs from the ellipsoid by up to ~0.5 % and the UTM scale factor stays
    /// within 0.9996..1.001 inside a zone.
    #[test]
    fn utm_and_haversine_distances_agree(la in -70.0f64..70.0, lo in lon(), dn in -700.0f64..700.0, de in -700.0f64..700.0) {
        let a = to_utm(la, lo).unwrap();
        let b = vpr_geo::Utm { easting: a.easting + de, northing: a.northing + dn, zone: a.zone };
        let (lb, ob) = from_utm(b).unwrap();
        let grid = (de * de + dn * dn).sqrt();
        prop_assume!(grid > 1.0);
        let great = haversine(la, lo, lb, ob);
        prop_assert!((great - grid).abs() <= 0.007 * grid, "grid {grid:.3} m, great circle {great:.3} m");
    }

    /// The great-circle distance is a metric: zero on a point, symmetric, triangle inequality.
    #[test]
    fn haversine_is_a_metric(a in (lat(), lon()), b in (lat(), lon()), c in (lat(), lon())) {
        let d = |p: (f64, f64), q: (f64, f64)| haversine(p.0, p.1, q.0, q.1);
        prop_assert!(d(a, a).abs() < 1e-6);
        prop_assert!((d(a, b) - d(b, a)).abs() < 1e-6);
        prop_assert!(d(a, c) <= d(a, b) + d(b, c) + 1e-6);
    }
}

/// Matches scattered within a few hundred metres of a point, scores distinct (the estimate
/// breaks score ties by input order, so only distinct scores make it order-free): each score
/// is the previous one plus a random gap.
fn matches() -> impl Strategy<Value = Vec<Candidate>> {
    // Longitudes away from the antimeridian, so that a shift of 10 degrees stays a valid one.
    (-60.0f64..60.0, -165.0f64..165.0, prop::collection::vec((-0.003f64..0.003, -0.003f64..0.003, 0.001f32..0.1), 1..30)).prop_map(|(la, lo, v)| {
        let mut score = 0.0f32;
        v.into_iter()
            .map(|(dla, dlo, gap)| {
                score += gap;
                Candidate { lat: la + dla, lon: lo + dlo, score, heading_deg: None }
            })
            .collect()
    })
}

proptest! {
    #![proptest_config(config(1000))]

    /// The estimate does not depend on the order the matches come in.
    #[test]
    fn estimate_ignores_match_order((c, shuffled) in matches().prop_flat_map(|c| (Just(c.clone()), Just(c).prop_shuffle()))) {
        let cfg = EstimateConfig::default();
        let a = estimate_position(&c, &cfg).unwrap();
        let b = estimate_position(&shuffled, &cfg).unwrap();
        prop_assert!((a.lat - b.lat).abs() < 1e-12 && (a.lon - b.lon).abs() < 1e-12, "{a:?} vs {b:?}");
        prop_assert!((a.radius_m - b.radius_m).abs() < 1e-6 && (a.confidence - b.confidence).abs() < 1e-12);
        prop_assert_eq!(a.support, b.support);
    }

    /// Moving every match along its parallel by the same longitude moves the estimate by exactly
    /// that, and changes nothing else (great-circle distances depend on the longitude difference).
    #[test]
    fn estimate_moves_with_the_matches(c in matches(), shift in -10.0f64..10.0) {
        let cfg = EstimateConfig::default();
        let a = estimate_position(&c, &cfg).unwrap();
        let moved: Vec<Candidate> = c.iter().map(|m| Candidate { lon: m.lon + shift, ..m.clone() }).collect();
        let b = estimate_position(&moved, &cfg).unwrap();
        prop_assert!((b.lat - a.lat).abs() < 1e-9 && (b.lon - a.lon - shift).abs() < 1e-9, "{a:?} vs {b:?}");
        prop_assert!((a.radius_m - b.radius_m).abs() < 1e-3 && (a.confidence - b.confidence).abs() < 1e-9);
        prop_assert_eq!(a.support, b.support);
    }

    /// The estimate lies inside the box of the matches that support it, and its confidence is a
    /// share in (0, 1].
    #[test]
    fn estimate_lies_among_its_support(c in matches()) {
        let e = estimate_position(&c, &EstimateConfig::default()).unwrap();
        let m: Vec<&Candidate> = e.members.iter().map(|&i| &c[i]).collect();
        prop_assert!(!m.is_empty() && e.support == m.len());
        let (lo_la, hi_la) = m.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), c| (a.min(c.lat), b.max(c.lat)));
        let (lo_lo, hi_lo) = m.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), c| (a.min(c.lon), b.max(c.lon)));
        prop_assert!(e.lat >= lo_la - 1e-9 && e.lat <= hi_la + 1e-9 && e.lon >= lo_lo - 1e-9 && e.lon <= hi_lo + 1e-9, "{e:?}");
        prop_assert!(e.confidence > 0.0 && e.confidence <= 1.0 + 1e-12);
    }
}
