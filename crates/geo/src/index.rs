//! Uniform grid over planar coordinates for fixed-radius neighbour queries.
//!
//! For radius search with a known radius, a grid whose cell size equals the radius is both
//! simpler and faster than a k-d tree: a query touches at most 3x3 cells and each point is read
//! once per cell visit. Points are stored sorted by cell so that a cell is one contiguous slice.

use std::collections::HashMap;

use crate::error::GeoError;

/// Static index of 2-D points (metres, or frame numbers with y = 0).
#[derive(Debug, Clone)]
pub struct GridIndex {
    cell: f64,
    points: Vec<[f64; 2]>,
    /// Point ids ordered by cell.
    order: Vec<u32>,
    /// Cell key -> range into `order`.
    cells: HashMap<(i64, i64), (u32, u32)>,
}

impl GridIndex {
    /// Build an index with the given cell size (use the search radius you expect most often).
    pub fn new(points: Vec<[f64; 2]>, cell: f64) -> Result<Self, GeoError> {
        if !(cell.is_finite() && cell > 0.0) {
            return Err(GeoError::InvalidRadius(cell));
        }
        if let Some(p) = points.iter().find(|p| !p[0].is_finite() || !p[1].is_finite()) {
            return Err(GeoError::InvalidUtm { easting: p[0], northing: p[1] });
        }
        assert!(points.len() < u32::MAX as usize, "GridIndex holds at most 2^32-1 points");
        let key = |p: &[f64; 2]| ((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64);
        let mut keyed: Vec<((i64, i64), u32)> = points.iter().enumerate().map(|(i, p)| (key(p), i as u32)).collect();
        keyed.sort_unstable();
        let mut cells = HashMap::new();
        let mut start = 0usize;
        while start < keyed.len() {
            let k = keyed[start].0;
            let mut end = start + 1;
            while end < keyed.len() && keyed[end].0 == k {
                end += 1;
            }
            cells.insert(k, (start as u32, end as u32));
            start = end;
        }
        let order = keyed.into_iter().map(|(_, i)| i).collect();
        Ok(Self { cell, points, order, cells })
    }

    /// Number of indexed points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// True if no point is indexed.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Append to `out` the ids of all points within Euclidean distance `r` (inclusive) of `p`,
    /// in increasing id order.
    pub fn within(&self, p: [f64; 2], r: f64, out: &mut Vec<usize>) {
        let first = out.len();
        let r2 = r * r;
        let (x0, x1) = (((p[0] - r) / self.cell).floor() as i64, ((p[0] + r) / self.cell).floor() as i64);
        let (y0, y1) = (((p[1] - r) / self.cell).floor() as i64, ((p[1] + r) / self.cell).floor() as i64);
        for cx in x0..=x1 {
            for cy in y0..=y1 {
                if let Some(&(s, e)) = self.cells.get(&(cx, cy)) {
                    for &i in &self.order[s as usize..e as usize] {
                        let q = self.points[i as usize];
                        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
                        if dx * dx + dy * dy <= r2 {
                            out.push(i as usize);
                        }
                    }
                }
            }
        }
        out[first..].sort_unstable();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_brute_force_on_a_pseudo_random_cloud() {
        let mut s = 12345u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let pts: Vec<[f64; 2]> = (0..2000).map(|_| [rnd() * 500.0 - 250.0, rnd() * 300.0]).collect();
        let idx = GridIndex::new(pts.clone(), 17.0).unwrap();
        for r in [0.0, 5.0, 17.0, 40.0] {
            for q in pts.iter().step_by(37) {
                let mut got = Vec::new();
                idx.within(*q, r, &mut got);
                let want: Vec<usize> = (0..pts.len())
                    .filter(|&i| (pts[i][0] - q[0]).powi(2) + (pts[i][1] - q[1]).powi(2) <= r * r)
                    .collect();
                assert_eq!(got, want, "r={r}");
            }
        }
    }

    #[test]
    fn boundary_is_inclusive_and_bad_input_rejected() {
        let idx = GridIndex::new(vec![[0.0, 0.0], [3.0, 4.0], [3.0, 4.000001]], 5.0).unwrap();
        let mut out = Vec::new();
        idx.within([0.0, 0.0], 5.0, &mut out);
        assert_eq!(out, vec![0, 1]);
        assert!(GridIndex::new(vec![[f64::NAN, 0.0]], 1.0).is_err());
        assert!(GridIndex::new(vec![], 0.0).is_err());
        assert!(GridIndex::new(vec![], 1.0).unwrap().is_empty());
    }
}
