//! Robust model fitting: LO-RANSAC with MAGSAC++-style marginalised scoring.
//!
//! One iteration draws a minimal sample (uniformly, or PROSAC-ordered by match quality), rejects
//! degenerate samples (coincident / collinear points, orientation flips), solves for 1..3
//! models, and scores each over all correspondences. The score of a model is
//! `sum_i (1 - loss(r_i) / loss(tau))` over the residuals below the threshold `tau`:
//!
//! * [`Scoring::Magsac`] (default) — `loss` is the MAGSAC++ loss: the inlier residual of noise
//!   level sigma is modelled as chi-distributed with `k` degrees of freedom (`k` = the residual's
//!   dimension: 2 for the homography transfer error, 1 for the Sampson distance), and sigma is
//!   marginalised uniformly over `[0, sigma_max]`. The marginal density of a residual is the IRLS
//!   weight `w(r) ~ Gamma((k-1)/2, r^2 / 2 sigma_max^2)` (upper incomplete gamma) and the loss is
//!   its integral, `loss'(r) = w(r) r`, i.e. `loss ~ x Gamma((k-1)/2, x) + gamma((k+1)/2, x)` with
//!   `x = r^2 / 2 sigma_max^2` (closed forms through erf and E1 for k = 1..4; tabulated once per k
//!   in 1024 bins over `r^2 / tau^2`). Here `sigma_max = tau` and residuals beyond `tau` are
//!   outliers, so inlier sets mean the same as RANSAC's. (MAGSAC++ itself sets the cutoff at the
//!   0.99 quantile of the largest noise level, `sigma_max = tau / 3.03` for k = 2; on the planted
//!   tests that concentrates the weights on the smallest residuals and, once the true noise nears
//!   the threshold, loses accuracy: mean homography error 0.53 px with 15/50 failures against
//!   0.32 px with none at 1 px noise — measured with the `sigma_max = tau` calibration.)
//! * [`Scoring::Msac`] — truncated quadratic, `1 - r^2 / tau^2`.
//! * [`Scoring::Ransac`] — inlier count.
//!
//! Scoring stops early once the remaining points cannot lift a model above the best so far (each
//! point contributes at most 1), which makes most bad hypotheses cheap.
//!
//! Whenever a minimal-sample model becomes the best, it is locally optimised (LO-RANSAC): a few
//! iterations of iteratively reweighted least squares on its inliers, with the robust weights
//! above times the geometric reweighting that turns the algebraic DLT / 8-point error into the
//! transfer / Sampson error, then optionally an inner RANSAC of non-minimal samples drawn from its
//! inliers. The iteration budget adapts to the best inlier ratio `e`:
//! `N = log(1 - confidence) / log(1 - e^m)`, clamped to `[min_iterations, max_iterations]`.
//! The final model is polished by more IRLS iterations, and its inliers are the residuals `< tau`.

use crate::error::VerifyError;
use crate::geometry::{self, Normalizer, Point2};
use crate::linalg::Mat3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::OnceLock;

/// How a hypothesis is scored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scoring {
    /// Number of residuals below the threshold.
    Ransac,
    /// Truncated quadratic: `sum max(0, 1 - r^2 / tau^2)`.
    Msac,
    /// MAGSAC++ marginalised loss (see the module notes).
    Magsac,
}

/// Parameters of the robust fit.
#[derive(Clone, Debug, PartialEq)]
pub struct RansacConfig {
    /// Inlier threshold in pixels: forward transfer error `|x2 - H x1|` for homographies,
    /// Sampson distance for fundamental matrices.
    pub threshold: f64,
    /// Probability of having drawn at least one all-inlier sample when stopping.
    pub confidence: f64,
    /// Upper bound on the number of minimal samples drawn.
    pub max_iterations: usize,
    /// Lower bound on the number of samples (before the adaptive stop can apply).
    pub min_iterations: usize,
    /// Seed of the ChaCha8 generator: equal seeds give identical results.
    pub seed: u64,
    pub scoring: Scoring,
    /// Run local optimisation on every new best model.
    pub local_optimization: bool,
    /// IRLS iterations of each local optimisation.
    pub lo_irls_iterations: usize,
    /// Inner-RANSAC (non-minimal) samples of each local optimisation; 0 disables it.
    pub lo_inner_iterations: usize,
    /// IRLS iterations polishing the final model.
    pub final_irls_iterations: usize,
    /// PROSAC sampling along the quality order given to the fit (ignored without one).
    pub prosac: bool,
    /// Reject orientation-inconsistent minimal samples (mirrored homography samples, samples
    /// violating the oriented epipolar constraint).
    pub oriented: bool,
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig {
            threshold: 3.0,
            confidence: 0.999,
            max_iterations: 2000,
            min_iterations: 0,
            seed: 0,
            scoring: Scoring::Magsac,
            local_optimization: true,
            lo_irls_iterations: 4,
            lo_inner_iterations: 5,
            final_irls_iterations: 8,
            prosac: true,
            oriented: true,
        }
    }
}

impl RansacConfig {
    fn validate(&self) -> Result<(), VerifyError> {
        if !(self.threshold.is_finite() && self.threshold > 0.0) {
            return Err(VerifyError::Config(format!("threshold must be positive, got {}", self.threshold)));
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(VerifyError::Config(format!("confidence must be in (0, 1), got {}", self.confidence)));
        }
        if self.max_iterations == 0 {
            return Err(VerifyError::Config("max_iterations must be at least 1".into()));
        }
        Ok(())
    }
}

/// What a robust fit returns.
#[derive(Clone, Debug, PartialEq)]
pub struct RansacResult<M> {
    /// The model (pixel coordinates for [`find_homography`] / [`find_fundamental`]).
    pub model: M,
    /// Per correspondence: residual below the threshold.
    pub inliers: Vec<bool>,
    pub num_inliers: usize,
    /// Minimal samples drawn (degenerate ones included).
    pub iterations: usize,
    /// The model's score (see [`Scoring`]).
    pub score: f64,
    /// Local optimisations run.
    pub lo_runs: usize,
}

/// A model family RANSAC can fit. Coordinates are the estimator's own (normalised) units.
pub trait Estimator {
    type Model: Copy;
    /// Correspondences in a minimal sample.
    fn sample_size(&self) -> usize;
    /// Fewest correspondences the weighted least-squares fit accepts.
    fn non_minimal_size(&self) -> usize;
    fn num_points(&self) -> usize;
    /// Dimension of the residual (for the MAGSAC++ noise model).
    fn residual_dof(&self) -> usize;
    /// Models through the sample (empty when the sample is degenerate).
    fn minimal(&self, sample: &[usize], out: &mut Vec<Self::Model>);
    /// Squared residuals of points `start..start + out.len()`.
    fn residuals_sq(&self, m: &Self::Model, start: usize, out: &mut [f64]);
    /// Weighted least-squares fit on `idx` with robust weights `w`; `prev` (the model the
    /// weights came from) supplies the geometric reweighting.
    fn fit_weighted(&self, idx: &[usize], w: &[f64], prev: Option<&Self::Model>) -> Option<Self::Model>;
}

// ---------------------------------------------------------------------------------------------
// MAGSAC++ loss table

const TABLE_BINS: usize = 1024;

/// Normalised MAGSAC++ loss and IRLS weight over `u = r^2 / tau^2` in [0, 1].
struct MagsacTable {
    loss: Vec<f64>,
    weight: Vec<f64>,
}

/// erf by its Maclaurin series (accurate to ~1e-12 for the |z| <= 3 used here).
fn erf(z: f64) -> f64 {
    let (z2, mut term, mut sum) = (z * z, z, z);
    for n in 1..200 {
        term *= -z2 / n as f64;
        let t = term / (2 * n + 1) as f64;
        sum += t;
        if t.abs() < 1e-17 * sum.abs() {
            break;
        }
    }
    sum * 2.0 / std::f64::consts::PI.sqrt()
}

/// Exponential integral E1(x) = Gamma(0, x), x > 0, by its series (x <= ~10 here).
fn e1(x: f64) -> f64 {
    const EULER: f64 = 0.577_215_664_901_532_9;
    let (mut term, mut sum) = (1.0, 0.0);
    for k in 1..300 {
        term *= -x / k as f64;
        let t = term / k as f64;
        sum += t;
        if t.abs() < 1e-17 * sum.abs().max(1e-300) {
            break;
        }
    }
    -EULER - x.ln() - sum
}

/// Upper incomplete gamma Gamma(a, x) for a in {0, 1/2, 1, 3/2} (k = 1..4 degrees of freedom).
fn upper_gamma(a2: usize, x: f64) -> f64 {
    let sp = std::f64::consts::PI.sqrt();
    match a2 {
        0 => e1(x),
        1 => sp * (1.0 - erf(x.sqrt())),
        2 => (-x).exp(),
        _ => x.sqrt() * (-x).exp() + 0.5 * sp * (1.0 - erf(x.sqrt())),
    }
}

/// Lower incomplete gamma gamma(a + 1, x) for the same a.
fn lower_gamma_next(a2: usize, x: f64) -> f64 {
    let sp = std::f64::consts::PI.sqrt();
    match a2 {
        0 => 1.0 - (-x).exp(),
        1 => 0.5 * sp * erf(x.sqrt()) - x.sqrt() * (-x).exp(),
        2 => 1.0 - (1.0 + x) * (-x).exp(),
        _ => 0.75 * sp - (1.5 * upper_gamma(3, x) + x.powf(1.5) * (-x).exp()),
    }
}

impl MagsacTable {
    fn build(dof: usize) -> MagsacTable {
        // a = (dof - 1) / 2, carried as 2a.
        let a2 = dof - 1;
        // sigma_max = tau: x = r^2 / (2 sigma_max^2) = u / 2.
        let xs = |u: f64| u / 2.0;
        let rho = |x: f64| if x <= 0.0 { 0.0 } else { x * upper_gamma(a2, x) + lower_gamma_next(a2, x) };
        let rho_max = rho(xs(1.0));
        let x_min = xs(0.5 / TABLE_BINS as f64);
        let w0 = upper_gamma(a2, x_min);
        let mut loss = Vec::with_capacity(TABLE_BINS + 1);
        let mut weight = Vec::with_capacity(TABLE_BINS + 1);
        for j in 0..=TABLE_BINS {
            let x = xs(j as f64 / TABLE_BINS as f64);
            loss.push(rho(x) / rho_max);
            weight.push(upper_gamma(a2, x.max(x_min)) / w0);
        }
        MagsacTable { loss, weight }
    }

    fn get(dof: usize) -> &'static MagsacTable {
        static TABLES: [OnceLock<MagsacTable>; 4] = [OnceLock::new(), OnceLock::new(), OnceLock::new(), OnceLock::new()];
        let k = dof.clamp(1, 4);
        TABLES[k - 1].get_or_init(|| MagsacTable::build(k))
    }
}

/// The per-point score and IRLS weight of a residual.
struct Scorer {
    kind: Scoring,
    tau2: f64,
    inv_tau2: f64,
    table: &'static MagsacTable,
}

impl Scorer {
    fn new(kind: Scoring, tau: f64, dof: usize) -> Scorer {
        Scorer { kind, tau2: tau * tau, inv_tau2: 1.0 / (tau * tau), table: MagsacTable::get(dof) }
    }

    #[inline]
    fn bin(&self, r2: f64) -> usize {
        ((r2 * self.inv_tau2 * TABLE_BINS as f64 + 0.5) as usize).min(TABLE_BINS)
    }

    /// Contribution of an inlier residual (callers check `r2 < tau2`).
    #[inline]
    fn point(&self, r2: f64) -> f64 {
        match self.kind {
            Scoring::Ransac => 1.0,
            Scoring::Msac => 1.0 - r2 * self.inv_tau2,
            Scoring::Magsac => 1.0 - self.table.loss[self.bin(r2)],
        }
    }

    /// IRLS weight of an inlier residual.
    #[inline]
    fn weight(&self, r2: f64) -> f64 {
        match self.kind {
            Scoring::Ransac | Scoring::Msac => 1.0,
            Scoring::Magsac => self.table.weight[self.bin(r2)],
        }
    }
}

/// The MAGSAC++ loss normalised to [0, 1] at `u = r^2 / tau^2` (1 beyond the threshold), for
/// residuals of `dof` dimensions — exposed for documentation and tests.
pub fn magsac_loss(u: f64, dof: usize) -> f64 {
    if u >= 1.0 {
        return 1.0;
    }
    let t = MagsacTable::get(dof);
    t.loss[((u.max(0.0) * TABLE_BINS as f64 + 0.5) as usize).min(TABLE_BINS)]
}

// ---------------------------------------------------------------------------------------------
// Sampling

/// m distinct indices from 0..n (n >= m), by rejection (m is tiny).
fn draw_distinct(rng: &mut ChaCha8Rng, n: usize, out: &mut [usize]) {
    for k in 0..out.len() {
        loop {
            let v = rng.random_range(0..n);
            if !out[..k].contains(&v) {
                out[k] = v;
                break;
            }
        }
    }
}

/// PROSAC (Chum & Matas 2005): samples are drawn from a growing prefix of the correspondences
/// sorted by quality, the newest point of the prefix always included, so that the prefix reaches
/// all N points after about `t_n_total` samples; afterwards sampling is uniform.
struct Prosac<'a> {
    order: &'a [usize],
    m: usize,
    t: usize,
    n: usize,
    tn: f64,
    tn_prime: usize,
}

impl<'a> Prosac<'a> {
    fn new(order: &'a [usize], m: usize, t_n_total: usize) -> Prosac<'a> {
        let big_n = order.len();
        // T_m = T_N * prod_{i<m} (m - i) / (N - i): expected samples from the first m points.
        let mut tn = t_n_total as f64;
        for i in 0..m {
            tn *= (m - i) as f64 / (big_n - i) as f64;
        }
        Prosac { order, m, t: 0, n: m, tn, tn_prime: 1 }
    }

    fn draw(&mut self, rng: &mut ChaCha8Rng, out: &mut [usize]) {
        self.t += 1;
        let big_n = self.order.len();
        while self.t >= self.tn_prime && self.n < big_n {
            let next = self.tn * (self.n + 1) as f64 / (self.n + 1 - self.m) as f64;
            self.tn_prime += (next - self.tn).ceil().max(0.0) as usize;
            self.tn = next;
            self.n += 1;
        }
        if self.n >= big_n && self.t >= self.tn_prime {
            draw_distinct(rng, big_n, out);
        } else {
            // m - 1 from the first n - 1, plus the n-th.
            let m = out.len();
            draw_distinct(rng, self.n - 1, &mut out[..m - 1]);
            out[m - 1] = self.n - 1;
        }
        for v in out.iter_mut() {
            *v = self.order[*v];
        }
    }
}

/// PROSAC's stopping rule for the current best model: entry `n` is the fewest samples after
/// which sampling may stop while the prefix holds `n` points — the minimum over prefixes
/// `n* >= n` whose inlier count is non-random (above the 95 % quantile of a binomial with
/// `beta = 0.05`, normal approximation) of the samples needed at that prefix's inlier ratio.
fn prosac_stop_table(order: &[usize], inlier: &[bool], m: usize, confidence: f64) -> Vec<usize> {
    const BETA: f64 = 0.05;
    let big_n = order.len();
    let mut k = vec![usize::MAX; big_n + 2];
    let mut cnt = 0usize;
    for n in 1..=big_n {
        cnt += inlier[order[n - 1]] as usize;
        if n > m {
            let r = (n - m) as f64;
            let i_min = m as f64 + (r * BETA + 1.645 * (r * BETA * (1.0 - BETA)).sqrt()).ceil();
            if cnt as f64 >= i_min {
                k[n] = required_iterations(cnt as f64 / n as f64, m, confidence);
            }
        }
    }
    for n in (0..=big_n).rev() {
        k[n] = k[n].min(k[n + 1]);
    }
    k
}

/// Samples needed so that an all-inlier sample was drawn with probability `confidence`.
pub fn required_iterations(inlier_ratio: f64, sample_size: usize, confidence: f64) -> usize {
    let p = inlier_ratio.clamp(0.0, 1.0).powi(sample_size as i32);
    if p >= 1.0 - 1e-12 {
        return 1;
    }
    if p <= 1e-15 {
        return usize::MAX;
    }
    let n = (1.0 - confidence).ln() / (1.0 - p).ln();
    if n.is_finite() {
        n.ceil().max(1.0) as usize
    } else {
        usize::MAX
    }
}

// ---------------------------------------------------------------------------------------------
// The loop

const CHUNK: usize = 64;

struct Scratch {
    r2: Vec<f64>,
    idx: Vec<usize>,
    w: Vec<f64>,
}

/// (score, inliers) of a model, or None once it provably cannot exceed `bail_below`.
fn score_model<E: Estimator>(est: &E, m: &E::Model, sc: &Scorer, bail_below: f64, buf: &mut [f64; CHUNK]) -> Option<(f64, usize)> {
    let n = est.num_points();
    let (mut s, mut cnt) = (0.0, 0usize);
    let mut start = 0;
    while start < n {
        let end = (start + CHUNK).min(n);
        let b = &mut buf[..end - start];
        est.residuals_sq(m, start, b);
        for &r2 in b.iter() {
            if r2 < sc.tau2 {
                cnt += 1;
                s += sc.point(r2);
            }
        }
        if s + ((n - end) as f64) < bail_below {
            return None;
        }
        start = end;
    }
    Some((s, cnt))
}

/// Inliers of `m` with their IRLS weights into `scratch.idx` / `scratch.w`.
fn weighted_inliers<E: Estimator>(est: &E, m: &E::Model, sc: &Scorer, scratch: &mut Scratch) {
    let n = est.num_points();
    scratch.r2.resize(n, 0.0);
    est.residuals_sq(m, 0, &mut scratch.r2);
    scratch.idx.clear();
    scratch.w.clear();
    for (i, &r2) in scratch.r2.iter().enumerate() {
        if r2 < sc.tau2 {
            scratch.idx.push(i);
            scratch.w.push(sc.weight(r2));
        }
    }
}

/// Iteratively reweighted least squares from `m`; returns the best model seen with its score.
/// The score of successive refits need not increase monotonically, so every iteration runs
/// (until the score stops changing) and the best model is kept.
fn irls<E: Estimator>(est: &E, m: E::Model, score: (f64, usize), sc: &Scorer, iters: usize, scratch: &mut Scratch) -> (E::Model, (f64, usize)) {
    let mut best = (m, score);
    let (mut cur, mut cur_score) = (m, score.0);
    let mut buf = [0.0; CHUNK];
    for _ in 0..iters {
        weighted_inliers(est, &cur, sc, scratch);
        if scratch.idx.len() < est.non_minimal_size() {
            break;
        }
        let Some(next) = est.fit_weighted(&scratch.idx, &scratch.w, Some(&cur)) else { break };
        let Some(s) = score_model(est, &next, sc, 0.0, &mut buf) else { break };
        if s.0 > best.1 .0 {
            best = (next, s);
        }
        let converged = (s.0 - cur_score).abs() <= 1e-10 * s.0.max(1.0);
        cur = next;
        cur_score = s.0;
        if converged {
            break;
        }
    }
    best
}

/// LO step: IRLS, then optionally an inner RANSAC over non-minimal samples of the inliers.
fn local_optimize<E: Estimator>(
    est: &E,
    m: E::Model,
    score: (f64, usize),
    sc: &Scorer,
    cfg: &RansacConfig,
    rng: &mut ChaCha8Rng,
    scratch: &mut Scratch,
) -> (E::Model, (f64, usize)) {
    let mut best = irls(est, m, score, sc, cfg.lo_irls_iterations, scratch);
    if cfg.lo_inner_iterations == 0 {
        return best;
    }
    let mut buf = [0.0; CHUNK];
    let inner_size = (4 * est.sample_size()).max(est.non_minimal_size());
    weighted_inliers(est, &best.0, sc, scratch);
    let (mut pool, mut pool_w) = (scratch.idx.clone(), scratch.w.clone());
    if pool.len() <= inner_size {
        return best;
    }
    let mut pick = vec![0usize; inner_size];
    let mut sub = vec![0usize; inner_size];
    let mut sub_w = vec![0.0; inner_size];
    for _ in 0..cfg.lo_inner_iterations {
        draw_distinct(rng, pool.len(), &mut pick);
        for k in 0..inner_size {
            sub[k] = pool[pick[k]];
            sub_w[k] = pool_w[pick[k]];
        }
        let Some(cand) = est.fit_weighted(&sub, &sub_w, Some(&best.0)) else { continue };
        let Some(s) = score_model(est, &cand, sc, 0.0, &mut buf) else { continue };
        let refined = irls(est, cand, s, sc, 2, scratch);
        if refined.1 .0 > best.1 .0 {
            best = refined;
            weighted_inliers(est, &best.0, sc, scratch);
            pool.clone_from(&scratch.idx);
            pool_w.clone_from(&scratch.w);
            if pool.len() <= inner_size {
                break;
            }
        }
    }
    best
}

/// Robust fit of `est`'s model family. `tau` is the threshold in the estimator's units;
/// `order` (best first) enables PROSAC when `cfg.prosac` is set.
pub fn ransac<E: Estimator>(est: &E, tau: f64, cfg: &RansacConfig, order: Option<&[usize]>) -> Result<RansacResult<E::Model>, VerifyError> {
    cfg.validate()?;
    let n = est.num_points();
    let m = est.sample_size();
    if n < m {
        return Err(VerifyError::TooFewPoints { needed: m, got: n });
    }
    if let Some(o) = order {
        if o.len() != n || o.iter().any(|&i| i >= n) {
            return Err(VerifyError::Shape(format!("quality order has {} entries for {n} correspondences", o.len())));
        }
    }
    let sc = Scorer::new(cfg.scoring, tau, est.residual_dof());
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut prosac = match (cfg.prosac, order) {
        (true, Some(o)) => Some(Prosac::new(o, m, cfg.max_iterations)),
        _ => None,
    };
    let mut sample = vec![0usize; m];
    let mut models = Vec::with_capacity(3);
    let mut buf = [0.0; CHUNK];
    let mut scratch = Scratch { r2: Vec::with_capacity(n), idx: Vec::with_capacity(n), w: Vec::with_capacity(n) };
    let mut best: Option<(E::Model, (f64, usize))> = None;
    let mut limit = cfg.max_iterations;
    let mut iterations = 0;
    let mut lo_runs = 0;
    let mut prosac_stop: Vec<usize> = Vec::new();
    let min_iterations = cfg.min_iterations.min(cfg.max_iterations);
    while iterations < limit {
        if let Some(p) = prosac.as_ref() {
            if iterations >= min_iterations && prosac_stop.get(p.n).is_some_and(|&k| k <= iterations) {
                break;
            }
        }
        iterations += 1;
        match prosac.as_mut() {
            Some(p) => p.draw(&mut rng, &mut sample),
            None => draw_distinct(&mut rng, n, &mut sample),
        }
        est.minimal(&sample, &mut models);
        for model in models.drain(..) {
            let bar = best.as_ref().map_or(0.0, |b| b.1 .0);
            let Some(s) = score_model(est, &model, &sc, bar, &mut buf) else { continue };
            if best.is_some() && s.0 <= bar {
                continue;
            }
            let mut cand = (model, s);
            if cfg.local_optimization && s.1 >= est.non_minimal_size() {
                lo_runs += 1;
                let lo = local_optimize(est, model, s, &sc, cfg, &mut rng, &mut scratch);
                if lo.1 .0 > cand.1 .0 {
                    cand = lo;
                }
            }
            let ratio = cand.1 .1 as f64 / n as f64;
            limit = required_iterations(ratio, m, cfg.confidence).clamp(min_iterations.max(1), cfg.max_iterations);
            if let (Some(_), Some(o)) = (prosac.as_ref(), order) {
                scratch.r2.resize(n, 0.0);
                est.residuals_sq(&cand.0, 0, &mut scratch.r2);
                let mask: Vec<bool> = scratch.r2.iter().map(|&r| r < sc.tau2).collect();
                prosac_stop = prosac_stop_table(o, &mask, m, cfg.confidence);
            }
            best = Some(cand);
        }
    }
    let Some((model, s)) = best else { return Err(VerifyError::NoModel { iterations }) };
    let (model, s) = if cfg.final_irls_iterations > 0 && s.1 >= est.non_minimal_size() {
        irls(est, model, s, &sc, cfg.final_irls_iterations, &mut scratch)
    } else {
        (model, s)
    };
    let mut r2 = vec![0.0; n];
    est.residuals_sq(&model, 0, &mut r2);
    let inliers: Vec<bool> = r2.iter().map(|&r| r < sc.tau2).collect();
    let num_inliers = inliers.iter().filter(|&&b| b).count();
    Ok(RansacResult { model, inliers, num_inliers, iterations, score: s.0, lo_runs })
}

// ---------------------------------------------------------------------------------------------
// Estimators

/// Normalised correspondences shared by the two estimators.
#[derive(Clone, Debug)]
struct NormalizedPairs {
    x1: Vec<Point2>,
    x2: Vec<Point2>,
    nz: Normalizer,
}

impl NormalizedPairs {
    fn new(x1: &[Point2], x2: &[Point2], needed: usize) -> Result<Self, VerifyError> {
        geometry::check_pair(x1, x2, needed, None)?;
        let nz = Normalizer::fit(x1, x2).ok_or(VerifyError::Degenerate("all points coincide"))?;
        Ok(NormalizedPairs { x1: x1.iter().map(|&p| nz.apply1(p)).collect(), x2: x2.iter().map(|&p| nz.apply2(p)).collect(), nz })
    }
}

/// Homographies (4-point minimal, weighted DLT refit), residual = forward transfer error.
#[derive(Clone, Debug)]
pub struct HomographyEstimator {
    p: NormalizedPairs,
    /// Reject mirrored minimal samples.
    pub oriented: bool,
}

impl HomographyEstimator {
    pub fn new(x1: &[Point2], x2: &[Point2]) -> Result<Self, VerifyError> {
        Ok(HomographyEstimator { p: NormalizedPairs::new(x1, x2, 4)?, oriented: true })
    }
    pub fn normalizer(&self) -> &Normalizer {
        &self.p.nz
    }
}

impl Estimator for HomographyEstimator {
    type Model = Mat3;
    fn sample_size(&self) -> usize {
        4
    }
    fn non_minimal_size(&self) -> usize {
        5
    }
    fn num_points(&self) -> usize {
        self.p.x1.len()
    }
    fn residual_dof(&self) -> usize {
        2
    }
    fn minimal(&self, s: &[usize], out: &mut Vec<Mat3>) {
        out.clear();
        let a: [Point2; 4] = std::array::from_fn(|i| self.p.x1[s[i]]);
        let b: [Point2; 4] = std::array::from_fn(|i| self.p.x2[s[i]]);
        if geometry::sample_collinear(&a) || geometry::sample_collinear(&b) {
            return;
        }
        if self.oriented && !geometry::sample_orientation_consistent(&a, &b) {
            return;
        }
        if let Some(h) = geometry::homography_4pt_raw(&a, &b) {
            out.push(h);
        }
    }
    fn residuals_sq(&self, h: &Mat3, start: usize, out: &mut [f64]) {
        let m = &h.0;
        let (x1, x2) = (&self.p.x1[start..start + out.len()], &self.p.x2[start..start + out.len()]);
        for ((o, p), q) in out.iter_mut().zip(x1).zip(x2) {
            let w = m[2][0] * p[0] + m[2][1] * p[1] + m[2][2];
            let inv = 1.0 / w;
            let u = (m[0][0] * p[0] + m[0][1] * p[1] + m[0][2]) * inv - q[0];
            let v = (m[1][0] * p[0] + m[1][1] * p[1] + m[1][2]) * inv - q[1];
            let r = u * u + v * v;
            // A point mapped to (or beyond) infinity is no inlier.
            *o = if r.is_finite() { r } else { f64::INFINITY };
        }
    }
    fn fit_weighted(&self, idx: &[usize], w: &[f64], prev: Option<&Mat3>) -> Option<Mat3> {
        let pts = idx.iter().zip(w).map(|(&i, &wi)| {
            let (p, q) = (self.p.x1[i], self.p.x2[i]);
            let g = prev.map_or(1.0, |h| {
                let d = h.0[2][0] * p[0] + h.0[2][1] * p[1] + h.0[2][2];
                1.0 / (d * d).max(1e-12)
            });
            (p, q, wi * g)
        });
        geometry::homography_dlt_iter(pts, prev)
    }
}

/// Which minimal solver the fundamental-matrix estimator uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FundamentalSolver {
    /// 7-point (1..3 solutions per sample; fewer samples needed).
    SevenPoint,
    /// 8-point linear (one solution per sample).
    EightPoint,
}

/// Fundamental matrices (7- or 8-point minimal, weighted 8-point refit), residual = Sampson
/// distance.
#[derive(Clone, Debug)]
pub struct FundamentalEstimator {
    p: NormalizedPairs,
    pub solver: FundamentalSolver,
    /// Apply the oriented epipolar constraint to minimal samples.
    pub oriented: bool,
}

impl FundamentalEstimator {
    pub fn new(x1: &[Point2], x2: &[Point2], solver: FundamentalSolver) -> Result<Self, VerifyError> {
        let m = if solver == FundamentalSolver::SevenPoint { 7 } else { 8 };
        Ok(FundamentalEstimator { p: NormalizedPairs::new(x1, x2, m.max(8))?, solver, oriented: true })
    }
    pub fn normalizer(&self) -> &Normalizer {
        &self.p.nz
    }
}

impl Estimator for FundamentalEstimator {
    type Model = Mat3;
    fn sample_size(&self) -> usize {
        match self.solver {
            FundamentalSolver::SevenPoint => 7,
            FundamentalSolver::EightPoint => 8,
        }
    }
    fn non_minimal_size(&self) -> usize {
        8
    }
    fn num_points(&self) -> usize {
        self.p.x1.len()
    }
    fn residual_dof(&self) -> usize {
        1
    }
    fn minimal(&self, s: &[usize], out: &mut Vec<Mat3>) {
        out.clear();
        let k = s.len();
        let mut a = [[0.0; 2]; 8];
        let mut b = [[0.0; 2]; 8];
        for i in 0..k {
            a[i] = self.p.x1[s[i]];
            b[i] = self.p.x2[s[i]];
        }
        // Coincident points carry no information: degenerate sample.
        for i in 0..k {
            for j in 0..i {
                let d1 = (a[i][0] - a[j][0]).powi(2) + (a[i][1] - a[j][1]).powi(2);
                let d2 = (b[i][0] - b[j][0]).powi(2) + (b[i][1] - b[j][1]).powi(2);
                if d1 < 1e-16 || d2 < 1e-16 {
                    return;
                }
            }
        }
        match self.solver {
            FundamentalSolver::SevenPoint => geometry::fundamental_7pt_raw(&a[..7], &b[..7], out),
            FundamentalSolver::EightPoint => {
                if let Some(f) = geometry::fundamental_8pt_minimal(&a, &b) {
                    out.push(f);
                }
            }
        }
        if self.oriented {
            out.retain(|f| geometry::left_epipole(f).is_some_and(|e| geometry::oriented_consistent(f, e, &a[..k], &b[..k])));
        }
    }
    fn residuals_sq(&self, f: &Mat3, start: usize, out: &mut [f64]) {
        let m = &f.0;
        let (x1, x2) = (&self.p.x1[start..start + out.len()], &self.p.x2[start..start + out.len()]);
        for ((o, p), q) in out.iter_mut().zip(x1).zip(x2) {
            let fa = m[0][0] * p[0] + m[0][1] * p[1] + m[0][2];
            let fb = m[1][0] * p[0] + m[1][1] * p[1] + m[1][2];
            let fc = m[2][0] * p[0] + m[2][1] * p[1] + m[2][2];
            let gd = m[0][0] * q[0] + m[1][0] * q[1] + m[2][0];
            let ge = m[0][1] * q[0] + m[1][1] * q[1] + m[2][1];
            let num = q[0] * fa + q[1] * fb + fc;
            let den = fa * fa + fb * fb + gd * gd + ge * ge;
            let r = num * num / den;
            *o = if r.is_finite() { r } else { f64::INFINITY };
        }
    }
    fn fit_weighted(&self, idx: &[usize], w: &[f64], prev: Option<&Mat3>) -> Option<Mat3> {
        let pts = idx.iter().zip(w).map(|(&i, &wi)| {
            let (p, q) = (self.p.x1[i], self.p.x2[i]);
            let g = prev.map_or(1.0, |f| 1.0 / geometry::sampson_denominator(f, p, q).max(1e-12));
            (p, q, wi * g)
        });
        geometry::fundamental_8pt_iter(pts, prev)
    }
}

/// Robust homography `x2 ~ H x1` from pixel correspondences. `quality_order` (indices, best
/// first, e.g. by descriptor ratio) drives PROSAC when `cfg.prosac` is set. The returned H has
/// `H[2][2] = 1` where possible.
pub fn find_homography(x1: &[Point2], x2: &[Point2], cfg: &RansacConfig, quality_order: Option<&[usize]>) -> Result<RansacResult<Mat3>, VerifyError> {
    let mut est = HomographyEstimator::new(x1, x2)?;
    est.oriented = cfg.oriented;
    let nz = *est.normalizer();
    let r = ransac(&est, cfg.threshold * nz.scale, cfg, quality_order)?;
    Ok(RansacResult { model: nz.denormalize_homography(&r.model), ..r })
}

/// Robust fundamental matrix (`x2^T F x1 = 0`) from pixel correspondences; unit Frobenius norm.
pub fn find_fundamental(
    x1: &[Point2],
    x2: &[Point2],
    cfg: &RansacConfig,
    solver: FundamentalSolver,
    quality_order: Option<&[usize]>,
) -> Result<RansacResult<Mat3>, VerifyError> {
    let mut est = FundamentalEstimator::new(x1, x2, solver)?;
    est.oriented = cfg.oriented;
    let nz = *est.normalizer();
    let r = ransac(&est, cfg.threshold * nz.scale, cfg, quality_order)?;
    Ok(RansacResult { model: nz.denormalize_fundamental(&r.model), ..r })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn special_functions() {
        assert!((erf(1.0) - 0.842_700_792_949_714_9).abs() < 1e-13);
        assert!((erf(2.5) - 0.999_593_047_982_555).abs() < 1e-12);
        assert!((e1(1.0) - 0.219_383_934_395_520_3).abs() < 1e-12);
        assert!((e1(0.01) - 4.037_929_576_538_114).abs() < 1e-11);
        assert!((e1(6.0) - 3.600_824_521_800_055e-4).abs() < 1e-12);
        // gamma(a+1, x) -> Gamma(a+1) as x grows, and d/dx [x G(a,x) + g(a+1,x)] = G(a,x).
        for a2 in 0..4 {
            let (x, h) = (0.7, 1e-5);
            let f = |x: f64| x * upper_gamma(a2, x) + lower_gamma_next(a2, x);
            let d = (f(x + h) - f(x - h)) / (2.0 * h);
            assert!((d - upper_gamma(a2, x)).abs() < 1e-7, "a2 {a2}: {d} vs {}", upper_gamma(a2, x));
        }
    }

    #[test]
    fn magsac_loss_is_monotone_from_0_to_1() {
        for dof in 1..=4 {
            let t = MagsacTable::get(dof);
            assert_eq!(t.loss[0], 0.0);
            assert!((t.loss[TABLE_BINS] - 1.0).abs() < 1e-12);
            assert!(t.loss.windows(2).all(|w| w[1] >= w[0]), "dof {dof}");
            assert!(t.weight.windows(2).all(|w| w[1] <= w[0] + 1e-12), "dof {dof}");
        }
    }

    #[test]
    fn iteration_formula() {
        assert_eq!(required_iterations(1.0, 4, 0.99), 1);
        // 0.5^4 = 1/16: log(0.01)/log(15/16) = 71.4
        assert_eq!(required_iterations(0.5, 4, 0.99), 72);
        assert_eq!(required_iterations(0.0, 4, 0.99), usize::MAX);
    }

    #[test]
    fn prosac_draws_valid_distinct_samples() {
        let order: Vec<usize> = (0..50).rev().collect();
        let mut p = Prosac::new(&order, 4, 200);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut s = [0usize; 4];
        let mut max_seen = 0;
        for t in 0..400 {
            p.draw(&mut rng, &mut s);
            let mut u = s.to_vec();
            u.sort();
            u.dedup();
            assert_eq!(u.len(), 4);
            assert!(s.iter().all(|&v| v < 50));
            if t < 5 {
                // Early samples come from the best-ranked points (order is reversed).
                assert!(s.iter().all(|&v| v >= 30), "{s:?}");
            }
            max_seen = max_seen.max(p.n);
        }
        assert_eq!(max_seen, 50);
    }
}
