//! Per-query k-best lists with a threshold array the kernels compare against.
//!
//! Each query owns a sorted list of at most k (score, id) pairs, best first: higher score, then
//! lower id. `thr[q]` is the score a candidate must reach (`>=`) to be looked at: -inf while the
//! list has fewer than k entries, else the k-th best score. The kernels compare whole vectors of
//! scores against it and call [`TopKSet::push`] only for the rare lanes that pass, which applies
//! the exact rule (a tie with the k-th best enters only with a lower id). NaN never enters.

/// True if (s1, i1) ranks strictly before (s2, i2).
#[inline(always)]
pub(crate) fn beats(s1: f32, i1: u32, s2: f32, i2: u32) -> bool {
    s1 > s2 || (s1 == s2 && i1 < i2)
}

pub(crate) struct TopKSet {
    pub nq: usize,
    pub k: usize,
    /// nq x k scores and ids; entries `[q*k, q*k + len[q])` are valid, best first.
    pub scores: Vec<f32>,
    pub ids: Vec<u32>,
    pub len: Vec<u32>,
    /// Admission threshold per query; padded with +inf past `nq` (padding lanes never pass).
    pub thr: Vec<f32>,
}

impl TopKSet {
    /// `thr_len` >= nq: padded query lanes get +inf.
    pub fn new(nq: usize, k: usize, thr_len: usize) -> Self {
        let mut thr = vec![f32::INFINITY; thr_len.max(nq)];
        thr[..nq].fill(f32::NEG_INFINITY);
        TopKSet { nq, k, scores: vec![0.0; nq * k], ids: vec![0; nq * k], len: vec![0; nq], thr }
    }

    /// Offers candidate `id` with score `s` to query `q`.
    #[inline]
    pub fn push(&mut self, q: usize, s: f32, id: u32) {
        let k = self.k;
        if k == 0 || s.is_nan() {
            return;
        }
        let base = q * k;
        let len = self.len[q] as usize;
        let sc = &mut self.scores[base..base + k];
        let ids = &mut self.ids[base..base + k];
        if len == k && !beats(s, id, sc[k - 1], ids[k - 1]) {
            return;
        }
        // Position: after every entry that ranks before the candidate.
        let mut j = len.min(k - 1);
        while j > 0 && beats(s, id, sc[j - 1], ids[j - 1]) {
            sc[j] = sc[j - 1];
            ids[j] = ids[j - 1];
            j -= 1;
        }
        sc[j] = s;
        ids[j] = id;
        let len = (len + 1).min(k);
        self.len[q] = len as u32;
        if len == k {
            self.thr[q] = sc[k - 1];
        }
    }

    /// Merges several partial sets (disjoint database ranges) into FAISS-style outputs:
    /// nq x k scores (best first, -inf where missing) and ids (-1 where missing).
    pub fn merge_into_output(parts: &[TopKSet], nq: usize, k: usize) -> (Vec<f32>, Vec<i64>) {
        let mut out_s = vec![f32::NEG_INFINITY; nq * k];
        let mut out_i = vec![-1i64; nq * k];
        if k == 0 {
            return (out_s, out_i);
        }
        let mut cand: Vec<(f32, u32)> = Vec::with_capacity(parts.len() * k);
        for q in 0..nq {
            let os = &mut out_s[q * k..(q + 1) * k];
            let oi = &mut out_i[q * k..(q + 1) * k];
            if parts.len() == 1 {
                let p = &parts[0];
                let l = p.len[q] as usize;
                os[..l].copy_from_slice(&p.scores[q * k..q * k + l]);
                for (o, &i) in oi[..l].iter_mut().zip(&p.ids[q * k..q * k + l]) {
                    *o = i as i64;
                }
                continue;
            }
            cand.clear();
            for p in parts {
                let l = p.len[q] as usize;
                cand.extend(p.scores[q * k..q * k + l].iter().copied().zip(p.ids[q * k..q * k + l].iter().copied()));
            }
            // partial_cmp, not total_cmp: -0.0 and 0.0 tie (broken by id), as in `beats`; no NaN here.
            cand.sort_unstable_by(|a, b| b.0.partial_cmp(&a.0).unwrap_or(std::cmp::Ordering::Equal).then(a.1.cmp(&b.1)));
            for (j, &(s, i)) in cand.iter().take(k).enumerate() {
                os[j] = s;
                oi[j] = i as i64;
            }
        }
        (out_s, out_i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_best_with_id_ties() {
        let mut t = TopKSet::new(1, 3, 1);
        for (s, id) in [(1.0, 5), (2.0, 7), (2.0, 3), (0.5, 1), (2.0, 9), (1.0, 2), (f32::NAN, 0)] {
            t.push(0, s, id);
        }
        assert_eq!(&t.scores[..3], &[2.0, 2.0, 2.0]);
        assert_eq!(&t.ids[..3], &[3, 7, 9]);
        assert_eq!(t.thr[0], 2.0);
        t.push(0, 2.0, 4);
        assert_eq!(&t.ids[..3], &[3, 4, 7]);
    }
}
