//! Radius search on the real Pittsburgh 30k test split (Patch-NetVLAD's `pitts30k_test.npz`):
//! 6816 queries x 10000 database images, UTM zone 17N, 25 m positives.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Instant;

use vpr_geo::{within_radius, Position};

fn gt_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/ground-truth-only/PatchNetVLAD_gt")
}

/// Read one `(n, 2)` float64 member of an `.npz`.
fn npz_xy(path: &Path, member: &str) -> Vec<[f64; 2]> {
    let mut zip = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    let mut bytes = Vec::new();
    zip.by_name(member).unwrap().read_to_end(&mut bytes).unwrap();
    let (shape, data) = vpr_data::npy::from_bytes::<f64>(&bytes).unwrap();
    assert_eq!(shape[1], 2);
    data.chunks_exact(2).map(|c| [c[0], c[1]]).collect()
}

fn utm17(p: [f64; 2]) -> Position {
    Position::Utm { east: p[0], north: p[1], zone: 17, north_hemisphere: true }
}

#[test]
fn pittsburgh_30k_positives_within_25m_match_brute_force() {
    let npz = gt_dir().join("pitts30k_test.npz");
    let db: Vec<Position> = npz_xy(&npz, "utmDb.npy").into_iter().map(utm17).collect();
    let q: Vec<Position> = npz_xy(&npz, "utmQ.npy").into_iter().map(utm17).collect();
    assert_eq!((q.len(), db.len()), (6816, 10000));

    let t = Instant::now();
    let pos = within_radius(&db, &q, 25.0).unwrap();
    let elapsed = t.elapsed();
    let with_pos = pos.iter().filter(|p| !p.is_empty()).count();
    let total: usize = pos.iter().map(Vec::len).sum();
    println!(
        "pitts30k_test: {with_pos} of {} queries have >= 1 database image within 25 m \
         ({total} positive pairs); radius search took {:.1} ms",
        q.len(),
        elapsed.as_secs_f64() * 1e3
    );

    for qi in (0..q.len()).step_by(41) {
        let brute: Vec<usize> = (0..db.len()).filter(|&d| q[qi].distance(&db[d]).unwrap() <= 25.0).collect();
        assert_eq!(pos[qi], brute, "query {qi}");
    }
    // Sanity: the coordinates really are zone 17N (Pittsburgh, about 40.44 N 80.0 W).
    let (lat, lon) = db[0].to_latlon().unwrap();
    assert!((40.3..40.6).contains(&lat) && (-80.2..-79.8).contains(&lon), "{lat} {lon}");
}

#[test]
fn tokyo_247_coordinates_are_zone_54n() {
    let q = npz_xy(&gt_dir().join("tokyo247.npz"), "utmQ.npy");
    let p = Position::Utm { east: q[0][0], north: q[0][1], zone: 54, north_hemisphere: true };
    let (lat, lon) = p.to_latlon().unwrap();
    // Tokyo 24/7 queries are around Shibuya/Shinjuku, about 35.66 N 139.70 E.
    assert!((35.5..35.8).contains(&lat) && (139.5..139.9).contains(&lon), "{lat} {lon}");
    let back = vpr_geo::to_utm(lat, lon).unwrap();
    assert_eq!(back.zone.number, 54);
    assert!((back.easting - q[0][0]).abs() < 1e-6 && (back.northing - q[0][1]).abs() < 1e-6);
}
