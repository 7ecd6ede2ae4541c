//! Where was the query taken? A position estimate from the positions of its top-K matches.
//!
//! Top-1's position alone is fragile: one look-alike facade a kilometre away moves the answer by a
//! kilometre. Retrieval errors are scattered while correct matches agree (several views of the
//! same street corner), so the estimate is the *strongest spatial cluster* of the top-K: every
//! candidate seeds a cluster of the candidates within `cluster_radius_m`, clusters are weighted by
//! the softmax of their members' scores, and the heaviest wins. Its score-weighted centroid is
//! the estimate and its share of the total weight the confidence. When the database views carry
//! a camera heading, the query's heading is the circular weighted mean of the winning cluster's
//! headings (the query looks where they look).
//!
//! Scores are made scale-free before the softmax: each candidate's gap to the best score is
//! measured in units of the spread of the top-K scores (best minus median). Raw cosine
//! similarities differ by orders of magnitude between pipelines (a whitened 2048-D SPVP, an
//! unreduced 215,040-D one, GeM, re-ranked lists whose verified candidates jump ahead), so one
//! temperature on raw scores is too sharp for some and too flat for others; on the normalised
//! gaps one temperature behaves alike across them (measured on street-level Street View: the
//! estimate beats top-1's median error for every pipeline, where raw-score weighting was worse
//! than top-1 for most).
//!
//! The radius is a credible radius: the smallest circle around the estimate that holds
//! `coverage` of the softmax weight, each candidate counted as a disc of `min_radius_m` (the
//! database spacing bounds precision). When the top-K agree it is a few metres; when a rival
//! place holds real weight it grows to include it, so the truth lies inside about `coverage` of
//! the time instead of only when the first cluster is right.

use serde::{Deserialize, Serialize};

use crate::distance::{haversine, EARTH_MEAN_RADIUS_M};

/// One retrieved database image: its position and similarity to the query (higher is better).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    pub lat: f64,
    pub lon: f64,
    pub score: f32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_deg: Option<f64>,
}

/// Tuning of [`estimate_position`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EstimateConfig {
    /// Candidates within this distance of a seed vote for the same place (metres). 25 m is the
    /// usual "correct place" threshold of VPR benchmarks.
    pub cluster_radius_m: f64,
    /// Softmax temperature on normalised score gaps: a candidate whose score is one spread
    /// (best minus median of the top-K) below the best weighs `exp(-1 / temperature)` of it.
    pub temperature: f32,
    /// The radius never goes below this (metres): the database grid spacing bounds precision.
    pub min_radius_m: f64,
    /// At most this many candidates (the best-scored) are used.
    pub top_k: usize,
    /// Share of the weight the reported radius holds (the truth should lie inside about this
    /// often).
    #[serde(default = "default_coverage")]
    pub coverage: f64,
}

fn default_coverage() -> f64 {
    0.9
}

impl Default for EstimateConfig {
    /// Temperature 0.2 and coverage 0.9 were chosen on leave-one-out Street View (Cambridge,
    /// 2,048 views; MOP, VLAD, SPVP, SPoC, GeM): estimate median 0.84-0.96x top-1's, truth inside
    /// the radius 83-93 % (higher for the better pipelines).
    fn default() -> Self {
        Self { cluster_radius_m: 25.0, temperature: 0.2, min_radius_m: 5.0, top_k: 20, coverage: default_coverage() }
    }
}

pub use vpr_core::Estimate;

/// Estimates the query position from its candidates; `None` when no candidate has a valid
/// position. Candidates with a non-finite score are ignored. A candidate without a valid position
/// (NaN or out-of-range coordinates: a database image whose place is unknown) never joins a
/// cluster but keeps its share of the total weight, so it lowers the confidence: a place
/// supported by one located match among many unlocated ones is not a confident place.
pub fn estimate_position(cands: &[Candidate], cfg: &EstimateConfig) -> Option<Estimate> {
    let mut ranked: Vec<usize> = (0..cands.len()).filter(|&i| cands[i].score.is_finite()).collect();
    ranked.sort_by(|&a, &b| cands[b].score.total_cmp(&cands[a].score).then(a.cmp(&b)));
    ranked.truncate(cfg.top_k.max(1));
    let top_score = f64::from(cands[*ranked.first()?].score);
    let mut sorted: Vec<f64> = ranked.iter().map(|&i| f64::from(cands[i].score)).collect();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    // Gaps in units of the top-K spread; a list of equal scores weighs every candidate alike.
    let spread = (top_score - median).max(1e-9 * top_score.abs().max(1.0));
    let t = if cfg.temperature > 0.0 { f64::from(cfg.temperature) } else { 1.0 };
    let w = |i: usize| ((f64::from(cands[i].score) - top_score) / (spread * t)).exp();
    let total: f64 = ranked.iter().map(|&i| w(i)).sum();
    let placed = |c: &Candidate| c.lat.is_finite() && c.lon.is_finite() && c.lat.abs() <= 90.0 && c.lon.abs() <= 180.0;
    let order: Vec<usize> = ranked.iter().copied().filter(|&i| placed(&cands[i])).collect();
    let best = *order.first()?;
    let weight: Vec<f64> = order.iter().map(|&i| w(i)).collect();

    // Local planar frame around the best candidate: metres east/north. At city scale the
    // equirectangular error is far below the retrieval error.
    let (lat0, lon0) = (cands[best].lat, cands[best].lon);
    let cos0 = lat0.to_radians().cos().max(1e-6);
    let to_xy = |lat: f64, lon: f64| {
        let mut dlon = lon - lon0;
        if dlon > 180.0 {
            dlon -= 360.0;
        } else if dlon < -180.0 {
            dlon += 360.0;
        }
        (dlon.to_radians() * cos0 * EARTH_MEAN_RADIUS_M, (lat - lat0).to_radians() * EARTH_MEAN_RADIUS_M)
    };
    let xy: Vec<(f64, f64)> = order.iter().map(|&i| to_xy(cands[i].lat, cands[i].lon)).collect();
    let r2 = cfg.cluster_radius_m * cfg.cluster_radius_m;
    let members_of = |seed: usize| -> Vec<usize> {
        (0..order.len())
            .filter(|&j| {
                let (dx, dy) = (xy[j].0 - xy[seed].0, xy[j].1 - xy[seed].1);
                dx * dx + dy * dy <= r2
            })
            .collect()
    };
    // Heaviest cluster; on a tie the one seeded by the better-ranked candidate.
    let mut winner: Option<(f64, Vec<usize>)> = None;
    for seed in 0..order.len() {
        let m = members_of(seed);
        let w: f64 = m.iter().map(|&j| weight[j]).sum();
        if winner.as_ref().is_none_or(|(bw, _)| w > *bw * (1.0 + 1e-12)) {
            winner = Some((w, m));
        }
    }
    let (cw, members) = winner?;
    let (mut ex, mut ey) = (0.0, 0.0);
    for &j in &members {
        ex += weight[j] * xy[j].0;
        ey += weight[j] * xy[j].1;
    }
    ex /= cw;
    ey /= cw;
    // Credible radius: grow a circle around the estimate until it holds `coverage` of all the
    // weight (unlocated candidates count but can never be inside, which widens it).
    let mut reach: Vec<(f64, f64)> = (0..order.len()).map(|j| (((xy[j].0 - ex).powi(2) + (xy[j].1 - ey).powi(2)).sqrt() + cfg.min_radius_m, weight[j])).collect();
    reach.sort_by(|a, b| a.0.total_cmp(&b.0));
    let goal = cfg.coverage.clamp(0.0, 1.0) * total;
    let mut held = 0.0;
    let mut radius = reach.last().map_or(cfg.min_radius_m, |r| r.0);
    for &(r, wj) in &reach {
        held += wj;
        if held >= goal * (1.0 - 1e-12) {
            radius = r;
            break;
        }
    }
    let lat = lat0 + (ey / EARTH_MEAN_RADIUS_M).to_degrees();
    let mut lon = lon0 + (ex / (EARTH_MEAN_RADIUS_M * cos0)).to_degrees();
    if lon > 180.0 {
        lon -= 360.0;
    } else if lon < -180.0 {
        lon += 360.0;
    }
    let (mut hs, mut hc, mut hw) = (0.0, 0.0, 0.0);
    for &j in &members {
        if let Some(h) = cands[order[j]].heading_deg.filter(|h| h.is_finite()) {
            hs += weight[j] * h.to_radians().sin();
            hc += weight[j] * h.to_radians().cos();
            hw += weight[j];
        }
    }
    // Opposing headings cancel out; report none rather than an arbitrary direction.
    let heading_deg = (hw > 0.0 && (hs * hs + hc * hc).sqrt() > 1e-3 * hw).then(|| hs.atan2(hc).to_degrees().rem_euclid(360.0));
    Some(Estimate {
        lat,
        lon,
        radius_m: radius.max(cfg.min_radius_m),
        confidence: (cw / total).clamp(0.0, 1.0),
        heading_deg,
        support: members.len(),
        members: members.iter().map(|&j| order[j]).collect(),
    })
}

/// Great-circle distance from an estimate to a position (metres).
pub fn error_m(e: &Estimate, lat: f64, lon: f64) -> f64 {
    haversine(e.lat, e.lon, lat, lon)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(lat: f64, lon: f64, score: f32, heading: Option<f64>) -> Candidate {
        Candidate { lat, lon, score, heading_deg: heading }
    }

    // Daejeon, where the paper's database is; 1e-4 deg of latitude is ~11 m.
    const LAT: f64 = 36.35;
    const LON: f64 = 127.38;

    #[test]
    fn agreeing_cluster_beats_a_lone_better_outlier() {
        // Top-1 is an outlier 1 km away; ranks 2-5 agree on one corner.
        let mut cands = vec![
            c(LAT + 0.009, LON, 0.80, None),
            c(LAT, LON, 0.79, Some(90.0)),
            c(LAT + 0.0001, LON, 0.78, Some(80.0)),
            c(LAT, LON + 0.0001, 0.78, Some(100.0)),
            c(LAT - 0.0001, LON, 0.77, None),
        ];
        // The rest of a top-20: weaker matches scattered over the city.
        for i in 0..15 {
            cands.push(c(LAT + 0.003 * (i as f64 - 7.0), LON - 0.004 * (i % 4) as f64, 0.62 - 0.005 * i as f32, None));
        }
        let e = estimate_position(&cands, &EstimateConfig::default()).unwrap();
        assert_eq!(e.support, 4);
        assert_eq!(e.members[0], 1);
        assert!(!e.members.contains(&0));
        assert!(error_m(&e, LAT, LON) < 10.0, "{e:?}");
        assert!(e.confidence > 0.5 && e.confidence < 1.0, "{e:?}");
        // The outlier keeps real weight, so a 90 % radius must reach it: that is what makes the
        // radius honest when the cluster is wrong.
        assert!(e.radius_m > 900.0 && e.radius_m < 1100.0, "{e:?}");
        let loose = estimate_position(&cands, &EstimateConfig { coverage: 0.5, ..Default::default() }).unwrap();
        assert!(loose.radius_m >= 5.0 && loose.radius_m < 30.0, "{loose:?}");
        assert!((e.heading_deg.unwrap() - 90.0).abs() < 5.0, "{e:?}");
    }

    #[test]
    fn a_clearly_better_match_wins_alone() {
        let cands = vec![c(LAT, LON, 0.95, None), c(LAT + 0.01, LON, 0.60, None), c(LAT + 0.0101, LON, 0.60, None)];
        let e = estimate_position(&cands, &EstimateConfig::default()).unwrap();
        assert_eq!(e.members, vec![0]);
        assert_eq!((e.lat, e.lon), (LAT, LON));
        assert_eq!(e.radius_m, 5.0);
        assert!(e.confidence > 0.98, "{e:?}");
    }

    #[test]
    fn invalid_candidates_are_ignored_and_nothing_gives_none() {
        assert!(estimate_position(&[], &EstimateConfig::default()).is_none());
        let bad = [c(f64::NAN, LON, 0.9, None), c(95.0, LON, 0.9, None), c(LAT, LON, f32::NAN, None)];
        assert!(estimate_position(&bad, &EstimateConfig::default()).is_none());
        // An unlocated better match lowers the confidence of the located one.
        let mixed = [bad[0], c(LAT, LON, 0.9, None)];
        let e = estimate_position(&mixed, &EstimateConfig::default()).unwrap();
        assert_eq!(e.members, vec![1]);
        assert!((e.confidence - 0.5).abs() < 1e-9, "{e:?}");
        let nan_score = [bad[2], c(LAT, LON, 0.5, None)];
        assert_eq!(estimate_position(&nan_score, &EstimateConfig::default()).unwrap().confidence, 1.0);
    }

    #[test]
    fn opposite_headings_give_no_heading_and_the_antimeridian_is_handled() {
        let cands = [c(0.0, 179.99995, 0.9, Some(0.0)), c(0.0, -179.99995, 0.9, Some(180.0))];
        let e = estimate_position(&cands, &EstimateConfig::default()).unwrap();
        assert_eq!(e.support, 2);
        assert!(e.heading_deg.is_none());
        assert!(e.lon.abs() > 179.9999, "{e:?}");
        let d = haversine(e.lat, e.lon, 0.0, 180.0);
        assert!(d < 1.0, "{d}");
    }
}
