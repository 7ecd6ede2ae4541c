//! Geometric verification of retrieval candidates and re-ranking of a shortlist.
//!
//! [`verify`] matches the query's local features to a candidate's (mutual NN + ratio test),
//! fits a homography or a fundamental matrix robustly, and reports the verified inliers.
//! [`rerank`] verifies the first `verify_top` candidates of a shortlist in parallel (rayon) and
//! orders them by [`RerankScore`].
//!
//! # Score
//!
//! The default, [`RerankScore::Standardized`] `{ min_inliers: 15, weight: 6, saturation: 100 }`:
//! `score = (global - global_1) / sigma + weight * min(inliers, saturation) / saturation` for
//! candidates with `inliers >= min_inliers`, the first term alone for the others, where
//! `global_1` is the shortlist's best global score and `sigma` the standard deviation of its
//! first 20. Why: the global score and the inliers are both evidence, and neither should decide
//! alone. Measured on real Street View (2,048 leave-one-out queries), ranking verified
//! candidates purely by inliers (the rule below) gained nothing over the first stage (R@1 82.7
//! both): a wrong place with repeated shopfronts verifies as well as the right one; the fused
//! score gained 1.9 points, flat for weights 4..12. Measuring the global score in units of the
//! shortlist's own spread makes one weight fit every pipeline (a whitened 2,048-D descriptor's
//! inner products spread over ~0.01, an unwhitened one's over ~0.1).
//!
//! [`RerankScore::Lexicographic`] `{ min_inliers: 15 }`:
//!
//! 1. candidates with `inliers >= min_inliers` ("verified") come first, ordered by inliers
//!    (descending), ties by first-stage rank;
//! 2. then every other candidate, in first-stage order.
//!
//! Why: an inlier count is evidence on a different scale from a global similarity. Below a
//! threshold it is dominated by chance — a random candidate yields a few inliers because RANSAC
//! picks the best of many hypotheses — and would only add noise to the first-stage order, so
//! there the global score is kept as it is. Above it the probability that the inliers arose by
//! chance is negligible (under a homography with a 3 px threshold, a random match lands within
//! the threshold of the predicted point with probability ~ pi 3^2 / (640 x 480) ~ 1e-4; fifteen
//! of them doing so at once does not happen by chance), so a verified candidate outranks any
//! unverified one; among verified candidates the inlier count measures how much structure
//! they share, i.e. the closeness of the viewpoints, which is what place recognition ranks.
//! The shortlist is assumed to come best-first (its order is the first-stage ranking, so any
//! global-score convention works); ties between verified candidates keep that order.
//!
//! [`RerankScore::Fused`] `{ min_inliers, weight, saturation }` is the soft rule on the raw global
//! score:
//! `score = global + weight * min(inliers, saturation) / saturation` when
//! `inliers >= min_inliers`, else `global` (higher is better, candidates sorted by it, ties by
//! first-stage rank). The bonus is bounded, so a much stronger global match can still beat a
//! weakly verified one, and saturates because past `saturation` inliers more of them add no
//! certainty. With `weight` larger than the spread of global scores it reduces to the
//! lexicographic rule with inliers capped at `saturation`.
//!
//! With `enabled = false` the shortlist is returned in its order, unverified.

use crate::error::VerifyError;
use crate::geometry::Point2;
use crate::linalg::Mat3;
use crate::matching::{match_packed, Correspondence, MatchConfig, MatchScratch, PackedQuery};
use crate::quant::DbDescriptors;
use crate::ransac::{find_fundamental, find_homography, FundamentalSolver, RansacConfig};
use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;
use std::borrow::Borrow;

/// Which geometric model verifies a candidate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelKind {
    /// Planar scene / rotating camera (facades, far scenes): 8 DOF, 2-D residual.
    Homography,
    /// General rigid scene: 7 DOF, 1-D residual (weaker: random matches satisfy an epipolar
    /// constraint far more easily, so inlier counts of wrong candidates are higher).
    Fundamental,
}

/// Parameters of one verification.
#[derive(Clone, Debug, PartialEq)]
pub struct VerifyConfig {
    pub matching: MatchConfig,
    pub ransac: RansacConfig,
    pub model: ModelKind,
    pub fundamental_solver: FundamentalSolver,
    /// Fewer matches than this skip the fit (the candidate cannot be verified anyway).
    pub min_matches: usize,
}

impl Default for VerifyConfig {
    /// Tuned for re-ranking throughput: the int8 matching kernel (2.5-3x faster than f32; on
    /// the tests its matches equal the f32 ones in >= 99.9 % of cases), at most 1000 samples,
    /// a lighter local optimisation (2 inner samples, 3 + 4 IRLS iterations: the inlier counts
    /// it produces are within 0.5 of the heavier default on the planted benchmarks).
    fn default() -> Self {
        VerifyConfig {
            matching: MatchConfig { kernel: crate::matching::Kernel::Int8, ..MatchConfig::default() },
            ransac: RansacConfig { max_iterations: 1000, lo_inner_iterations: 2, lo_irls_iterations: 3, final_irls_iterations: 4, ..RansacConfig::default() },
            model: ModelKind::Homography,
            fundamental_solver: FundamentalSolver::SevenPoint,
            min_matches: 12,
        }
    }
}

/// How the verification ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VerifyStatus {
    /// A model was fitted.
    Fitted,
    /// Fewer than `min_matches` matches: not fitted.
    TooFewMatches,
    /// The matches were degenerate (collinear, coincident, every sample rejected).
    Degenerate,
}

/// Result of verifying one candidate.
#[derive(Clone, Debug, PartialEq)]
pub struct Verification {
    /// Putative correspondences (query index, candidate index, similarity, ratio).
    pub matches: Vec<Correspondence>,
    /// Per match: geometrically verified.
    pub inlier_mask: Vec<bool>,
    /// Number of verified matches.
    pub inliers: usize,
    pub model_kind: ModelKind,
    /// Pixel-coordinate model (`x_cand ~ H x_query`, or `x_cand^T F x_query = 0`).
    pub model: Option<Mat3>,
    /// RANSAC samples drawn.
    pub iterations: usize,
    pub status: VerifyStatus,
}

/// A query's local features, prepared once for many verifications.
#[derive(Clone, Debug)]
pub struct QueryFeatures {
    packed: PackedQuery,
    kp: Vec<Point2>,
}

impl QueryFeatures {
    /// From (N, 2) keypoints in pixels and (N, D) unit descriptors.
    pub fn new(kp: ArrayView2<f32>, desc: ArrayView2<f32>) -> Result<QueryFeatures, VerifyError> {
        let kp = keypoints(kp, desc.nrows(), "query")?;
        Ok(QueryFeatures { packed: PackedQuery::new(desc)?, kp })
    }
    pub fn len(&self) -> usize {
        self.kp.len()
    }
    pub fn is_empty(&self) -> bool {
        self.kp.is_empty()
    }
    /// The packed descriptors (for calling the matcher directly).
    pub fn packed(&self) -> &PackedQuery {
        &self.packed
    }
}

fn keypoints(kp: ArrayView2<f32>, n: usize, what: &str) -> Result<Vec<Point2>, VerifyError> {
    if kp.dim() != (n, 2) {
        return Err(VerifyError::Shape(format!("{what} keypoints are {:?}, expected ({n}, 2)", kp.dim())));
    }
    if kp.iter().any(|v| !v.is_finite()) {
        return Err(VerifyError::NonFinite("keypoint coordinates"));
    }
    Ok(kp.rows().into_iter().map(|r| [r[0] as f64, r[1] as f64]).collect())
}

/// A database image's stored local features.
#[derive(Clone, Debug, PartialEq)]
pub struct CandidateFeatures {
    /// (N, 2) keypoints in pixels.
    pub kp: Array2<f32>,
    /// N descriptors.
    pub desc: DbDescriptors,
}

/// Verify one candidate: match, then fit. Malformed input (shapes, NaN) is an error; too few or
/// degenerate matches are an unverified result.
pub fn verify(
    query_kp: ArrayView2<f32>,
    query_desc: ArrayView2<f32>,
    cand_kp: ArrayView2<f32>,
    cand_desc: &DbDescriptors,
    cfg: &VerifyConfig,
) -> Result<Verification, VerifyError> {
    let q = QueryFeatures::new(query_kp, query_desc)?;
    verify_prepared(&q, cand_kp, cand_desc, cfg, &mut MatchScratch::default())
}

/// [`verify`] with a prepared query and a reusable conversion buffer.
pub fn verify_prepared(
    q: &QueryFeatures,
    cand_kp: ArrayView2<f32>,
    cand_desc: &DbDescriptors,
    cfg: &VerifyConfig,
    scratch: &mut MatchScratch,
) -> Result<Verification, VerifyError> {
    let ckp = cand_kp;
    if ckp.dim() != (cand_desc.len(), 2) {
        return Err(VerifyError::Shape(format!("candidate keypoints are {:?}, expected ({}, 2)", ckp.dim(), cand_desc.len())));
    }
    if ckp.iter().any(|v| !v.is_finite()) {
        return Err(VerifyError::NonFinite("keypoint coordinates"));
    }
    let matches = match_packed(&q.packed, cand_desc, &cfg.matching, scratch)?;
    let unverified = |matches: Vec<Correspondence>, status| Verification {
        inlier_mask: vec![false; matches.len()],
        matches,
        inliers: 0,
        model_kind: cfg.model,
        model: None,
        iterations: 0,
        status,
    };
    let needed = match cfg.model {
        ModelKind::Homography => 4,
        ModelKind::Fundamental => 8,
    };
    if matches.len() < cfg.min_matches.max(needed) {
        return Ok(unverified(matches, VerifyStatus::TooFewMatches));
    }
    let x1: Vec<Point2> = matches.iter().map(|m| q.kp[m.query as usize]).collect();
    let x2: Vec<Point2> = matches.iter().map(|m| [ckp[[m.db as usize, 0]] as f64, ckp[[m.db as usize, 1]] as f64]).collect();
    // PROSAC order: most distinctive first (ratio ascending, then similarity descending).
    let mut order: Vec<usize> = (0..matches.len()).collect();
    order.sort_by(|&a, &b| matches[a].ratio.total_cmp(&matches[b].ratio).then(matches[b].similarity.total_cmp(&matches[a].similarity)).then(a.cmp(&b)));
    let fit = match cfg.model {
        ModelKind::Homography => find_homography(&x1, &x2, &cfg.ransac, Some(&order)),
        ModelKind::Fundamental => find_fundamental(&x1, &x2, &cfg.ransac, cfg.fundamental_solver, Some(&order)),
    };
    match fit {
        Ok(r) => Ok(Verification {
            matches,
            inlier_mask: r.inliers,
            inliers: r.num_inliers,
            model_kind: cfg.model,
            model: Some(r.model),
            iterations: r.iterations,
            status: VerifyStatus::Fitted,
        }),
        Err(VerifyError::Degenerate(_)) | Err(VerifyError::NoModel { .. }) | Err(VerifyError::TooFewPoints { .. }) => {
            Ok(unverified(matches, VerifyStatus::Degenerate))
        }
        Err(e) => Err(e),
    }
}

/// How verified inliers and the global score combine (see the module notes).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RerankScore {
    /// Verified (`inliers >= min_inliers`) first by inliers, then the rest in first-stage order.
    Lexicographic { min_inliers: usize },
    /// `global + weight * min(inliers, saturation) / saturation` for verified candidates.
    Fused { min_inliers: usize, weight: f32, saturation: usize },
    /// [`RerankScore::Fused`] on the global score standardised by the shortlist's spread:
    /// `(global - best) / sigma_20 + weight * min(inliers, saturation) / saturation`.
    Standardized { min_inliers: usize, weight: f32, saturation: usize },
}

impl RerankScore {
    /// The weight of verified geometry in the default rule (flat for 4..12 on street imagery).
    pub const DEFAULT_WEIGHT: f32 = 6.0;
    /// The default rule (see the module notes).
    pub const DEFAULT: RerankScore = RerankScore::Standardized { min_inliers: 15, weight: Self::DEFAULT_WEIGHT, saturation: 100 };
}

/// Candidates whose global scores set the unit of [`RerankScore::Standardized`].
const SPREAD_OF: usize = 20;

/// `(best, sigma)` of a shortlist's first [`SPREAD_OF`] global scores; sigma 1 when they are all
/// equal (or there is one), so a standardised score is then the plain gap to the best.
fn spread<Id>(shortlist: &[(Id, f32)]) -> (f64, f64) {
    let g: Vec<f64> = shortlist.iter().take(SPREAD_OF).map(|(_, s)| *s as f64).filter(|s| s.is_finite()).collect();
    let Some(best) = g.iter().copied().reduce(f64::max) else { return (0.0, 1.0) };
    let mean = g.iter().sum::<f64>() / g.len() as f64;
    let sd = (g.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / g.len() as f64).sqrt();
    (best, if sd > 1e-12 * best.abs().max(1e-30) { sd } else { 1.0 })
}

/// Parameters of the re-ranking.
#[derive(Clone, Debug, PartialEq)]
pub struct RerankConfig {
    /// false: return the shortlist unchanged, without verifying.
    pub enabled: bool,
    /// Verify only the first this many candidates; the rest follow in first-stage order.
    pub verify_top: usize,
    pub verify: VerifyConfig,
    pub score: RerankScore,
}

impl Default for RerankConfig {
    fn default() -> Self {
        RerankConfig { enabled: true, verify_top: 100, verify: VerifyConfig::default(), score: RerankScore::DEFAULT }
    }
}

/// One re-ranked candidate.
#[derive(Clone, Debug, PartialEq)]
pub struct Reranked<Id> {
    pub id: Id,
    pub global_score: f32,
    /// Position in the shortlist (0-based).
    pub first_stage_rank: usize,
    /// Putative matches and verified inliers (0 when not verified).
    pub matches: usize,
    pub inliers: usize,
    /// `inliers >= min_inliers`.
    pub verified: bool,
    /// The value sorted on: inliers for verified candidates under `Lexicographic` (others -1),
    /// the fused score under `Fused` / `Standardized` (every candidate of the shortlist, verified
    /// or not, on the same scale), the global score when disabled.
    pub score: f64,
    /// Whether the candidate's features were found and verified (false: not attempted).
    pub checked: bool,
}

/// splitmix64: an independent per-candidate seed, so results do not depend on scheduling.
fn mix_seed(seed: u64, i: u64) -> u64 {
    let mut z = seed ^ i.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Re-rank a shortlist `(id, global_score)` (best first). `lookup` returns a candidate's
/// stored features (None: the candidate stays unverified). Candidates are verified in parallel
/// on the current rayon pool; the result is the same for any number of threads.
pub fn rerank<Id, F, D>(query: &QueryFeatures, shortlist: &[(Id, f32)], lookup: F, cfg: &RerankConfig) -> Result<Vec<Reranked<Id>>, VerifyError>
where
    Id: Clone + Send + Sync,
    F: Fn(&Id) -> Option<D> + Sync,
    D: Borrow<CandidateFeatures>,
{
    let plain = |rank: usize, id: &Id, g: f32| Reranked {
        id: id.clone(),
        global_score: g,
        first_stage_rank: rank,
        matches: 0,
        inliers: 0,
        verified: false,
        score: g as f64,
        checked: false,
    };
    if !cfg.enabled {
        return Ok(shortlist.iter().enumerate().map(|(r, (id, g))| plain(r, id, *g)).collect());
    }
    let n_verify = cfg.verify_top.min(shortlist.len());
    let (best, sigma) = spread(shortlist);
    let standardize = |g: f32| (g as f64 - best) / sigma;
    let results: Vec<Result<Option<(usize, usize)>, VerifyError>> = shortlist[..n_verify]
        .par_iter()
        .enumerate()
        .map_init(MatchScratch::default, |scratch, (rank, (id, _))| {
            let Some(feat) = lookup(id) else { return Ok(None) };
            let feat = feat.borrow();
            let mut vcfg = cfg.verify.clone();
            vcfg.ransac.seed = mix_seed(cfg.verify.ransac.seed, rank as u64);
            let v = verify_prepared(query, feat.kp.view(), &feat.desc, &vcfg, scratch)?;
            Ok(Some((v.matches.len(), v.inliers)))
        })
        .collect();
    let mut head = Vec::with_capacity(n_verify);
    for (rank, ((id, g), r)) in shortlist[..n_verify].iter().zip(results).enumerate() {
        let mut c = plain(rank, id, *g);
        if let Some((m, inl)) = r? {
            c.checked = true;
            c.matches = m;
            c.inliers = inl;
        }
        match cfg.score {
            RerankScore::Lexicographic { min_inliers } => {
                c.verified = c.checked && c.inliers >= min_inliers;
                c.score = if c.verified { c.inliers as f64 } else { -1.0 };
            }
            RerankScore::Fused { min_inliers, weight, saturation } => {
                c.verified = c.checked && c.inliers >= min_inliers;
                let bonus = if c.verified { weight as f64 * (c.inliers.min(saturation.max(1)) as f64 / saturation.max(1) as f64) } else { 0.0 };
                c.score = *g as f64 + bonus;
            }
            RerankScore::Standardized { min_inliers, weight, saturation } => {
                c.verified = c.checked && c.inliers >= min_inliers;
                let bonus = if c.verified { weight as f64 * (c.inliers.min(saturation.max(1)) as f64 / saturation.max(1) as f64) } else { 0.0 };
                c.score = standardize(*g) + bonus;
            }
        }
        head.push(c);
    }
    // Lexicographic: unverified keep first-stage order (score -1 ties, broken by rank).
    head.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.first_stage_rank.cmp(&b.first_stage_rank)));
    head.extend(shortlist[n_verify..].iter().enumerate().map(|(k, (id, g))| {
        let mut c = plain(n_verify + k, id, *g);
        if matches!(cfg.score, RerankScore::Standardized { .. }) {
            c.score = standardize(*g);
        }
        c
    }));
    Ok(head)
}
