//! Top-k selection without sorting every score.
//!
//! A search scores every candidate (millions for exact search) but keeps only k. [`TopK`] collects
//! candidates into a buffer of 2k and, when it fills, keeps the best k with `select_nth_unstable`
//! (linear time), so the cost per candidate is one comparison against the current k-th best.
//! Ordering is total and deterministic: higher score first, ties broken by the smaller id, so
//! results do not depend on thread scheduling or block order.

use std::cmp::Ordering;

/// One candidate: an internal "higher is better" score and a database id (the type every stage
/// shares).
pub use vpr_core::Hit;

/// Ranking order: better first (higher score, then smaller id). NaN scores rank last.
#[inline]
pub fn better_first(a: &Hit, b: &Hit) -> Ordering {
    match b.score.partial_cmp(&a.score) {
        Some(Ordering::Equal) => a.id.cmp(&b.id),
        Some(o) => o,
        None => a.score.is_nan().cmp(&b.score.is_nan()).then(a.id.cmp(&b.id)),
    }
}

/// True if `a` ranks strictly before `b`.
#[inline]
fn beats(a: &Hit, b: &Hit) -> bool {
    better_first(a, b) == Ordering::Less
}

/// Bounded collector of the k best hits.
#[derive(Clone, Debug)]
pub struct TopK {
    k: usize,
    /// Buffer length at which the buffer is compacted back to k hits.
    cap: usize,
    buf: Vec<Hit>,
    /// The k-th best hit after the last compaction; anything not beating it can be discarded.
    worst: Option<Hit>,
}

impl TopK {
    pub fn new(k: usize) -> Self {
        let cap = 2 * k.max(1);
        TopK { k, cap, buf: Vec::with_capacity(cap), worst: None }
    }

    /// Forgets all hits (keeps the allocation) so one collector serves many queries.
    pub fn clear(&mut self) {
        self.buf.clear();
        self.worst = None;
    }

    pub fn k(&self) -> usize {
        self.k
    }

    /// The score a new candidate must beat to have a chance, or -inf while fewer than k are held.
    #[inline]
    pub fn threshold(&self) -> f32 {
        self.worst.map_or(f32::NEG_INFINITY, |w| w.score)
    }

    #[inline]
    pub fn push(&mut self, score: f32, id: u32) {
        if self.k == 0 {
            return;
        }
        let hit = Hit { score, id };
        if let Some(w) = &self.worst {
            if !beats(&hit, w) {
                return;
            }
        }
        self.buf.push(hit);
        if self.buf.len() >= self.cap {
            self.compact();
        }
    }

    /// Pushes a contiguous run of scores whose ids are `first_id + i`.
    #[inline]
    pub fn push_slice(&mut self, scores: &[f32], first_id: u32) {
        let mut thr = self.threshold();
        for (i, &s) in scores.iter().enumerate() {
            // Cheap pre-filter on the score alone; `push` applies the exact tie rule.
            if s >= thr {
                self.push(s, first_id + i as u32);
                thr = self.threshold();
            }
        }
    }

    /// Merges another collector's hits into this one.
    pub fn merge(&mut self, other: &TopK) {
        for h in &other.buf {
            self.push(h.score, h.id);
        }
    }

    fn compact(&mut self) {
        if self.buf.len() > self.k {
            self.buf.select_nth_unstable_by(self.k - 1, better_first);
            self.buf.truncate(self.k);
        }
        if self.buf.len() == self.k {
            self.worst = self.buf.iter().copied().max_by(better_first);
        }
    }

    /// The best min(k, pushed) hits, best first.
    pub fn into_sorted(mut self) -> Vec<Hit> {
        self.sorted_in_place();
        self.buf
    }

    /// Sorts the held hits best first and returns them (the collector can be cleared and reused).
    pub fn sorted_in_place(&mut self) -> &[Hit] {
        self.compact();
        self.buf.sort_unstable_by(better_first);
        &self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn reference(scores: &[f32], k: usize) -> Vec<Hit> {
        let mut all: Vec<Hit> = scores.iter().enumerate().map(|(i, &s)| Hit { score: s, id: i as u32 }).collect();
        all.sort_by(better_first);
        all.truncate(k);
        all
    }

    #[test]
    fn matches_full_sort_with_ties() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for trial in 0..200 {
            let n = rng.random_range(0..500);
            let k = rng.random_range(0..40);
            // Few distinct values force many ties, which must be broken by id.
            let levels = if trial % 2 == 0 { 5 } else { 1000 };
            let scores: Vec<f32> = (0..n).map(|_| rng.random_range(0..levels) as f32).collect();
            let mut t = TopK::new(k);
            if trial % 3 == 0 {
                t.push_slice(&scores, 0);
            } else {
                // Pushed in a scrambled order, as a parallel search would.
                let mut order: Vec<usize> = (0..n).collect();
                for i in (1..order.len()).rev() {
                    order.swap(i, rng.random_range(0..=i));
                }
                for i in order {
                    t.push(scores[i], i as u32);
                }
            }
            assert_eq!(t.into_sorted(), reference(&scores, k), "trial {trial} n={n} k={k}");
        }
    }

    #[test]
    fn merge_equals_single_pass() {
        let scores: Vec<f32> = (0..1000).map(|i| ((i * 7919) % 101) as f32).collect();
        let mut a = TopK::new(10);
        let mut b = TopK::new(10);
        a.push_slice(&scores[..400], 0);
        b.push_slice(&scores[400..], 400);
        a.merge(&b);
        assert_eq!(a.into_sorted(), reference(&scores, 10));
    }

    #[test]
    fn nan_ranks_last() {
        let mut t = TopK::new(2);
        t.push_slice(&[f32::NAN, 1.0, f32::NAN, 0.5], 0);
        let ids: Vec<u32> = t.into_sorted().iter().map(|h| h.id).collect();
        assert_eq!(ids, vec![1, 3]);
    }
}
