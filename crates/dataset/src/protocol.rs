//! Leave-one-out: a single-capture set (every image is a database image) evaluated by taking each
//! image in turn as the query against all the others.
//!
//! Street View style sets have one capture per place, so there is no separate query traverse.
//! Each image is a query; it must not be matched with the views cut from its own panorama (the
//! same capture, trivially similar) nor with panoramas the source lists twice (`same_as`: byte
//! identical captures under another id). Everything else in the database is fair game, and the
//! positives are the other images within D metres that look the same way (see
//! `truth::TruthFilter::heading_tolerance_deg`).

use std::collections::HashMap;

use crate::dataset::Dataset;

/// Per query (= per database image of a leave-one-out dataset), the sorted database indices it
/// must never be matched with: itself, every image of its own panorama, and every image of a
/// panorama that it names in `same_as` or that names it. Items without a panorama id form a
/// group of their own.
pub fn exclusions(ds: &Dataset) -> Vec<Vec<usize>> {
    let group = |i: usize| ds.db[i].panorama_id.clone().unwrap_or_else(|| format!("\u{0}item{i}"));
    let mut members: HashMap<String, Vec<usize>> = HashMap::new();
    for i in 0..ds.db.len() {
        members.entry(group(i)).or_default().push(i);
    }
    // Groups declared identical, in both directions.
    let mut same: HashMap<String, Vec<String>> = HashMap::new();
    for (i, it) in ds.db.iter().enumerate() {
        for other in &it.same_as {
            same.entry(group(i)).or_default().push(other.clone());
            same.entry(other.clone()).or_default().push(group(i));
        }
    }
    (0..ds.queries.len())
        .map(|q| {
            let g = group(q.min(ds.db.len().saturating_sub(1)));
            let mut out: Vec<usize> = vec![q];
            out.extend(members.get(&g).into_iter().flatten());
            for o in same.get(&g).into_iter().flatten() {
                out.extend(members.get(o).into_iter().flatten());
            }
            out.sort_unstable();
            out.dedup();
            out.retain(|&i| i < ds.db.len());
            out
        })
        .collect()
}

/// The smallest angle between two headings, in degrees (0..=180).
pub fn heading_difference(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::dataset::Item;
    use vpr_geo::Position;

    /// A small hand-made manifest: panoramas p0 (2 views), p1 (2 views), p2 (1 view) where p2 is
    /// declared the same capture as p0, and p3 with no panorama id.
    pub(crate) fn loo_manifest() -> Dataset {
        let item = |path: &str, pano: Option<&str>, same: &[&str], heading: f32, lat: f64| Item {
            path: path.into(),
            position: Some(Position::LatLon { lat, lon: 0.1 }),
            heading_deg: Some(heading),
            panorama_id: pano.map(str::to_string),
            same_as: same.iter().map(|s| s.to_string()).collect(),
            time: None,
        };
        let db = vec![
            item("a0.jpg", Some("p0"), &[], 0.0, 50.0),
            item("a90.jpg", Some("p0"), &[], 90.0, 50.0),
            item("b0.jpg", Some("p1"), &[], 0.0, 50.00005),
            item("b90.jpg", Some("p1"), &[], 90.0, 50.00005),
            item("c0.jpg", Some("p2"), &["p0"], 0.0, 50.0),
            item("d0.jpg", None, &[], 0.0, 50.0001),
        ];
        Dataset { name: "loo".into(), queries: db.clone(), db, positives: None, default_threshold: None, leave_one_out: true }
    }

    #[test]
    fn own_panorama_and_same_as_groups_are_excluded() {
        let ds = loo_manifest();
        let ex = exclusions(&ds);
        assert_eq!(ex[0], vec![0, 1, 4], "a0: its panorama p0 and p2 (same_as p0)");
        assert_eq!(ex[1], vec![0, 1, 4]);
        assert_eq!(ex[2], vec![2, 3]);
        assert_eq!(ex[4], vec![0, 1, 4], "c0 names p0: p0 is excluded for it too");
        assert_eq!(ex[5], vec![5], "no panorama id: only itself");
        assert_eq!(heading_difference(350.0, 10.0), 20.0);
        assert_eq!(heading_difference(90.0, 270.0), 180.0);
    }
}
