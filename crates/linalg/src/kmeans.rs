//! Visual-word codebooks: k-means with k-means++ seeding.
//!
//! VLAD, BoW, MOP and SPVP all quantise local descriptors against a
//! codebook; the paper trains 256 words on 10 million DELF descriptors
//! (40-D). Training therefore has to scale to millions of rows:
//!
//! * **Seeding** is k-means++ (D² sampling) on a seeded random subset of at
//!   most [`KMeansConfig::init_max_points`] rows, driven by a ChaCha RNG so a
//!   given seed always yields the same codebook.
//! * **Lloyd iterations** fuse assignment and accumulation in one pass over
//!   the data: rayon tasks each take a block of
//!   8192 rows, compute distances via a
//!   matrix product (`||x||² - 2x·c + ||c||²`), and accumulate per-word sums
//!   in f64. Block partials are reduced in block order, so the result does not
//!   depend on thread scheduling.
//! * **Pruning** (Hamerly 2010): each point keeps a lower bound on its
//!   distance to every centroid other than its own. After an update the bound
//!   shrinks by the largest centroid move; a point whose exact distance to its
//!   own centroid is still below the bound cannot change word, so the full
//!   K-way search is only run for the others. Results are those of plain
//!   Lloyd; late iterations, where centroids barely move, get much cheaper.
//! * **Empty clusters** are repaired after every update by moving each empty
//!   word onto the point that is currently farthest from its own centroid
//!   (taken from a cluster with more than one member), as scikit-learn does.

use ndarray::{Array2, ArrayView2, Axis};
use rand::seq::index;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{shape_err, LinalgError, Result};
use crate::nearest::{NearestCentroids, CHUNK_ROWS};
use crate::random::{sample_rows, select_rows};

/// Parameters of [`Codebook::train`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KMeansConfig {
    /// Upper bound on Lloyd iterations.
    pub max_iters: usize,
    /// Stop when the inertia decreases by less than this fraction between two
    /// iterations (e.g. `1e-4` = 0.01 %). Training also stops as soon as no
    /// point changes its word.
    pub tol: f64,
    /// Seed of the ChaCha RNG used for subsampling and k-means++.
    pub seed: u64,
    /// k-means++ seeding looks at a random subset of at most this many rows.
    /// D² sampling is sequential in the number of words, so running it on all
    /// of 10 million rows would cost more than the Lloyd iterations; 64 Ki
    /// rows (256 per word at k = 256) give seeds of the same quality.
    pub init_max_points: usize,
    /// Train on a seeded subset of at most this many rows per centroid (FAISS caps at 256):
    /// coarse quantisers need cell shapes, not every point. None: all rows.
    pub max_points_per_centroid: Option<usize>,
    /// Scale centroids to unit length after every update (spherical k-means), as FAISS does for
    /// inner-product coarse quantisers: the inner-product assignment used at search time then
    /// agrees with the L2 assignment used in training.
    pub spherical: bool,
}

impl Default for KMeansConfig {
    fn default() -> Self {
        Self {
            max_iters: 50,
            tol: 1e-4,
            seed: 0,
            init_max_points: 65_536,
            max_points_per_centroid: None,
            spherical: false,
        }
    }
}

/// What happened in one Lloyd iteration, passed to the progress callback of
/// [`Codebook::train_with`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterationReport {
    /// 0-based iteration number.
    pub iteration: usize,
    /// Sum of squared distances of all points to their assigned centroid,
    /// measured before this iteration's centroid update.
    pub inertia: f64,
    /// Points whose word changed relative to the previous iteration (all
    /// points on iteration 0).
    pub changed: usize,
    /// Empty clusters that were re-seeded in this iteration.
    pub repaired: usize,
    /// Points that needed the full K-way search (the rest were kept by the
    /// pruning bound); all points on iteration 0.
    pub searched: usize,
}

/// A visual vocabulary: `K` centroids ("words") of dimension `D`, one per row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Codebook {
    /// `K x D` centroid matrix.
    pub centroids: Array2<f32>,
}

impl Codebook {
    /// Wraps a centroid matrix, checking it is non-empty and finite.
    pub fn new(centroids: Array2<f32>) -> Result<Self> {
        if centroids.nrows() == 0 || centroids.ncols() == 0 {
            return Err(LinalgError::InvalidArgument(format!(
                "codebook must have at least one word of positive dimension, got {}x{}",
                centroids.nrows(),
                centroids.ncols()
            )));
        }
        if centroids.iter().any(|v| !v.is_finite()) {
            return Err(LinalgError::NonFinite("codebook centroids"));
        }
        Ok(Self { centroids })
    }

    /// Number of words `K`.
    pub fn k(&self) -> usize {
        self.centroids.nrows()
    }

    /// Descriptor dimension `D`.
    pub fn dim(&self) -> usize {
        self.centroids.ncols()
    }

    /// Index of the nearest word for every row of `x` (`N x D`). Ties go to
    /// the lowest index.
    pub fn assign(&self, x: ArrayView2<f32>) -> Result<Vec<u32>> {
        Ok(self.assign_with_distances(x)?.0)
    }

    /// Nearest word and squared Euclidean distance to it for every row of `x`.
    pub fn assign_with_distances(&self, x: ArrayView2<f32>) -> Result<(Vec<u32>, Vec<f32>)> {
        if self.k() == 0 {
            return Err(LinalgError::InvalidArgument("codebook has no words".into()));
        }
        NearestCentroids::new(self.centroids.view()).search(x)
    }

    /// Trains a `k`-word codebook on the rows of `data` (`N x D`).
    ///
    /// Returns the codebook and the inertia of every Lloyd iteration (see
    /// [`IterationReport::inertia`]).
    pub fn train(data: ArrayView2<f32>, k: usize, cfg: &KMeansConfig) -> Result<(Codebook, Vec<f64>)> {
        Self::train_with(data, k, cfg, |_| {})
    }

    /// [`Codebook::train`] with a callback invoked after every iteration (for
    /// progress bars and logging).
    pub fn train_with(
        data: ArrayView2<f32>,
        k: usize,
        cfg: &KMeansConfig,
        on_iter: impl FnMut(&IterationReport),
    ) -> Result<(Codebook, Vec<f64>)> {
        check_data(data, k)?;
        let cap = cfg.max_points_per_centroid.map(|m| k.saturating_mul(m.max(1)));
        let subset;
        let data = match cap {
            Some(cap) if data.nrows() > cap => {
                subset = sample_rows(data, cap, cfg.seed ^ 0x5eed_5a3b);
                subset.view()
            }
            _ => data,
        };
        let init = kmeans_plus_plus(data, k, cfg.init_max_points, cfg.seed)?;
        Self::refine(data, Codebook { centroids: init }, cfg, on_iter)
    }

    /// Runs Lloyd iterations on `data` starting from the centroids of `init`
    /// (useful to continue training, or to start from a chosen seeding).
    pub fn refine(
        data: ArrayView2<f32>,
        init: Codebook,
        cfg: &KMeansConfig,
        mut on_iter: impl FnMut(&IterationReport),
    ) -> Result<(Codebook, Vec<f64>)> {
        let k = init.k();
        check_data(data, k)?;
        if init.dim() != data.ncols() {
            return Err(shape_err(
                "k-means refine",
                format!("initial centroids of dimension {}", data.ncols()),
                init.dim(),
            ));
        }
        let mut centroids = init.centroids;
        let n = data.nrows();
        let mut state = PointState {
            assignment: vec![u32::MAX; n],
            dist: vec![0.0; n],
            lower: vec![f32::NEG_INFINITY; n],
        };
        let mut log = Vec::new();
        for iteration in 0..cfg.max_iters {
            let prepared = NearestCentroids::new(centroids.view());
            let pass = lloyd_pass(data, centroids.view(), &prepared, &mut state)?;
            let mut sums = pass.sums;
            let mut counts = pass.counts;
            let repaired = repair_empty(data, &mut state, &mut sums, &mut counts);
            let old = centroids.clone();
            for (j, mut row) in centroids.rows_mut().into_iter().enumerate() {
                if counts[j] > 0 {
                    let inv = 1.0 / counts[j] as f64;
                    for (c, s) in row.iter_mut().zip(sums.row(j)) {
                        *c = (s * inv) as f32;
                    }
                }
            }
            if cfg.spherical {
                for mut row in centroids.rows_mut() {
                    let norm = row.dot(&row).sqrt();
                    if norm > 0.0 {
                        row.mapv_inplace(|v| v / norm);
                    }
                }
            }
            shrink_lower_bounds(old.view(), centroids.view(), &mut state);
            let prev = log.last().copied();
            log.push(pass.inertia);
            on_iter(&IterationReport {
                iteration,
                inertia: pass.inertia,
                changed: pass.changed,
                repaired,
                searched: pass.searched,
            });
            let converged_inertia = prev.is_some_and(|p: f64| p <= 0.0 || (p - pass.inertia) / p < cfg.tol);
            if repaired == 0 && (pass.changed == 0 || converged_inertia) {
                break;
            }
        }
        Ok((Codebook { centroids }, log))
    }
}

fn check_data(data: ArrayView2<f32>, k: usize) -> Result<()> {
    if k == 0 {
        return Err(LinalgError::InvalidArgument("k must be at least 1".into()));
    }
    if data.ncols() == 0 {
        return Err(LinalgError::InvalidArgument("training data has zero columns".into()));
    }
    if data.nrows() < k {
        return Err(LinalgError::InvalidArgument(format!(
            "k-means needs at least k = {k} points, got {}",
            data.nrows()
        )));
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err(LinalgError::NonFinite("k-means training data"));
    }
    Ok(())
}

/// Per-point state carried between Lloyd iterations.
struct PointState {
    /// Current word of each point (`u32::MAX` before the first pass).
    assignment: Vec<u32>,
    /// Exact squared distance to the assigned centroid, as of the last pass.
    dist: Vec<f32>,
    /// Lower bound on the Euclidean distance to every other centroid; a
    /// negative value forces a full search.
    lower: Vec<f32>,
}

/// Totals of one fused assignment + accumulation pass.
struct LloydPass {
    sums: Array2<f64>,
    counts: Vec<u64>,
    inertia: f64,
    changed: usize,
    searched: usize,
}

/// Per-block partial of [`lloyd_pass`].
struct BlockPartial {
    sums: Array2<f64>,
    counts: Vec<u64>,
    inertia: f64,
    changed: usize,
    searched: usize,
}

fn squared_distance(a: ndarray::ArrayView1<f32>, b: ndarray::ArrayView1<f32>) -> f32 {
    a.iter().zip(b.iter()).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Assigns every point (full K-way search only where the bounds cannot rule
/// out a change) and accumulates the per-word sums of the new assignment.
fn lloyd_pass(
    data: ArrayView2<f32>,
    centroids: ArrayView2<f32>,
    prepared: &NearestCentroids,
    state: &mut PointState,
) -> Result<LloydPass> {
    let (k, d) = (prepared.k(), prepared.dim());
    let partials: Vec<BlockPartial> = data
        .axis_chunks_iter(Axis(0), CHUNK_ROWS)
        .into_par_iter()
        .zip(state.assignment.par_chunks_mut(CHUNK_ROWS))
        .zip(state.dist.par_chunks_mut(CHUNK_ROWS))
        .zip(state.lower.par_chunks_mut(CHUNK_ROWS))
        .map_init(Vec::new, |scratch, (((blk, a), dist), lower)| {
            let mut todo = Vec::new();
            for (i, row) in blk.rows().into_iter().enumerate() {
                if a[i] == u32::MAX || lower[i] < 0.0 {
                    todo.push(i);
                    continue;
                }
                let d2 = squared_distance(row, centroids.row(a[i] as usize));
                dist[i] = d2;
                if d2.sqrt() >= lower[i] {
                    todo.push(i);
                }
            }
            let mut changed = 0;
            if !todo.is_empty() {
                let sub = blk.select(Axis(0), &todo);
                let m = todo.len();
                let (mut idx, mut d1, mut d2) = (vec![0u32; m], vec![0f32; m], vec![0f32; m]);
                prepared.search_block(sub.view(), scratch, &mut idx, &mut d1, Some(&mut d2))?;
                for (t, &i) in todo.iter().enumerate() {
                    if a[i] != idx[t] {
                        changed += 1;
                        a[i] = idx[t];
                    }
                    dist[i] = d1[t];
                    lower[i] = d2[t].sqrt();
                }
            }
            let mut sums = Array2::<f64>::zeros((k, d));
            let mut counts = vec![0u64; k];
            for (row, &w) in blk.rows().into_iter().zip(a.iter()) {
                let w = w as usize;
                counts[w] += 1;
                for (s, &x) in sums.row_mut(w).iter_mut().zip(row.iter()) {
                    *s += f64::from(x);
                }
            }
            let inertia = dist.iter().map(|&v| f64::from(v)).sum();
            Ok(BlockPartial { sums, counts, inertia, changed, searched: todo.len() })
        })
        .collect::<Result<Vec<_>>>()?;
    let mut sums = Array2::<f64>::zeros((k, d));
    let mut counts = vec![0u64; k];
    let mut inertia = 0.0;
    let mut changed = 0;
    let mut searched = 0;
    for p in partials {
        sums += &p.sums;
        for (c, pc) in counts.iter_mut().zip(&p.counts) {
            *c += pc;
        }
        inertia += p.inertia;
        changed += p.changed;
        searched += p.searched;
    }
    Ok(LloydPass { sums, counts, inertia, changed, searched })
}

/// After centroids move from `old` to `new`, the distance from a point to any
/// centroid other than its own can have shrunk by at most the largest move
/// among those centroids (triangle inequality).
fn shrink_lower_bounds(old: ArrayView2<f32>, new: ArrayView2<f32>, state: &mut PointState) {
    let moves: Vec<f32> = old
        .rows()
        .into_iter()
        .zip(new.rows())
        .map(|(a, b)| squared_distance(a, b).sqrt())
        .collect();
    let (mut first, mut first_idx, mut second) = (0f32, usize::MAX, 0f32);
    for (j, &m) in moves.iter().enumerate() {
        if m > first {
            second = first;
            first = m;
            first_idx = j;
        } else if m > second {
            second = m;
        }
    }
    // A little slack absorbs f32 rounding in the distances themselves.
    let slack = 1e-5;
    state
        .lower
        .par_iter_mut()
        .zip(state.assignment.par_iter())
        .for_each(|(l, &a)| {
            let shift = if a as usize == first_idx { second } else { first };
            *l = *l - shift - slack * (1.0 + l.abs());
        });
}

/// Re-seeds every empty cluster with the point farthest from its current
/// centroid, taking it out of its (multi-member) cluster. Returns the number
/// of clusters repaired.
fn repair_empty(data: ArrayView2<f32>, state: &mut PointState, sums: &mut Array2<f64>, counts: &mut [u64]) -> usize {
    let empty: Vec<usize> = (0..counts.len()).filter(|&j| counts[j] == 0).collect();
    if empty.is_empty() {
        return 0;
    }
    let dist = &state.dist;
    let mut order: Vec<usize> = (0..state.assignment.len()).collect();
    order.sort_unstable_by(|&a, &b| dist[b].total_cmp(&dist[a]).then(a.cmp(&b)));
    let mut candidates = order.into_iter();
    let mut repaired = 0;
    for j in empty {
        let Some(i) = candidates.find(|&i| counts[state.assignment[i] as usize] > 1) else {
            break;
        };
        let donor = state.assignment[i] as usize;
        let x = data.row(i);
        for (s, &v) in sums.row_mut(donor).iter_mut().zip(x.iter()) {
            *s -= f64::from(v);
        }
        counts[donor] -= 1;
        for (s, &v) in sums.row_mut(j).iter_mut().zip(x.iter()) {
            *s = f64::from(v);
        }
        counts[j] = 1;
        state.assignment[i] = j as u32;
        // Its bounds refer to the old word: force a full search next pass.
        state.lower[i] = f32::NEG_INFINITY;
        repaired += 1;
    }
    repaired
}

/// k-means++ seeding (Arthur & Vassilvitskii 2007) on a seeded random subset
/// of at most `max_points` rows of `data`. Deterministic for a given `seed`.
///
/// If fewer than `k` distinct points exist, the remaining seeds are drawn
/// uniformly (duplicates); Lloyd's empty-cluster repair then does what it can.
pub fn kmeans_plus_plus(data: ArrayView2<f32>, k: usize, max_points: usize, seed: u64) -> Result<Array2<f32>> {
    check_data(data, k)?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let m = data.nrows().min(max_points.max(k));
    let subset = if m < data.nrows() {
        select_rows(data, &index::sample(&mut rng, data.nrows(), m).into_vec())
    } else {
        data.to_owned()
    };
    let d = subset.ncols();
    let mut centroids = Array2::<f32>::zeros((k, d));
    let first = rng.random_range(0..m);
    centroids.row_mut(0).assign(&subset.row(first));
    let mut min_d2 = vec![f32::INFINITY; m];
    for c in 1..=k {
        let last = centroids.row(c - 1).to_owned();
        subset
            .axis_chunks_iter(Axis(0), 4096)
            .into_par_iter()
            .zip(min_d2.par_chunks_mut(4096))
            .for_each(|(blk, md)| {
                for (row, m) in blk.rows().into_iter().zip(md.iter_mut()) {
                    let d2: f32 = row.iter().zip(last.iter()).map(|(a, b)| (a - b) * (a - b)).sum();
                    if d2 < *m {
                        *m = d2;
                    }
                }
            });
        if c == k {
            break;
        }
        let total: f64 = min_d2.iter().map(|&v| f64::from(v)).sum();
        let pick = if total > 0.0 {
            let target = rng.random::<f64>() * total;
            let mut acc = 0.0;
            // Rounding can leave `target` just above the final partial sum;
            // then the last point with positive weight is the right pick.
            let mut chosen = None;
            let mut last_positive = 0;
            for (i, &v) in min_d2.iter().enumerate() {
                if v > 0.0 {
                    last_positive = i;
                    acc += f64::from(v);
                    if acc > target {
                        chosen = Some(i);
                        break;
                    }
                }
            }
            chosen.unwrap_or(last_positive)
        } else {
            rng.random_range(0..m)
        };
        centroids.row_mut(c).assign(&subset.row(pick));
    }
    Ok(centroids)
}

