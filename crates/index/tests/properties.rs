//! Property tests of the search core (proptest, fixed case counts): top-k selection agrees with
//! a full sort whatever the order, chunking and merging of the candidates; the product
//! quantiser's encoder picks the nearest centroid of every subspace, and its lookup-table score
//! is the score of the decoded vector.

use proptest::prelude::*;
use vpr_index::pq::{adc, ProductQuantizer, KSUB};
use vpr_index::topk::{better_first, TopK};
use vpr_index::{Hit, Metric};

/// `cases` cases from a fixed seed, so a run in CI is the same run everywhere (`PROPTEST_RNG_SEED=N`
/// draws another sample); no failure files are written into the source tree.
fn config(cases: u32) -> ProptestConfig {
    let mut c = ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() };
    if std::env::var_os("PROPTEST_RNG_SEED").is_none() {
        c.rng_seed = proptest::test_runner::RngSeed::Fixed(0x5eed_2026);
    }
    c
}


/// Scores from a few distinct values, so that ties (broken by id) are common.
fn scores() -> impl Strategy<Value = Vec<f32>> {
    prop::collection::vec((0u8..12).prop_map(|v| f32::from(v) * 0.25 - 1.0), 0..400)
}

fn reference(scores: &[f32], k: usize) -> Vec<Hit> {
    let mut all: Vec<Hit> = scores.iter().enumerate().map(|(i, &s)| Hit { score: s, id: i as u32 }).collect();
    all.sort_by(better_first);
    all.truncate(k);
    all
}

proptest! {
    #![proptest_config(config(2000))]

    /// Scores pushed in chunks (as the blocked search does) into several collectors that are
    /// then merged (as threads are): the same hits, in the same order, as sorting everything.
    #[test]
    fn topk_matches_a_full_sort(s in scores(), k in 0usize..40, cuts in prop::collection::vec(0usize..400, 0..6), parts in 1usize..4) {
        let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c.min(s.len())).collect();
        cuts.push(0);
        cuts.push(s.len());
        cuts.sort_unstable();
        let mut tops: Vec<TopK> = (0..parts).map(|_| TopK::new(k)).collect();
        for (i, w) in cuts.windows(2).enumerate() {
            tops[i % parts].push_slice(&s[w[0]..w[1]], w[0] as u32);
        }
        let mut all = TopK::new(k);
        for t in &tops {
            all.merge(t);
        }
        let got = all.into_sorted();
        prop_assert_eq!(got, reference(&s, k));
    }

    /// One score at a time, NaNs included: NaN ranks after every number, ties by id.
    #[test]
    fn topk_push_ranks_nan_last(s in prop::collection::vec(prop_oneof![4 => (0u8..8).prop_map(|v| f32::from(v)), 1 => Just(f32::NAN)], 0..200), k in 1usize..30) {
        let mut t = TopK::new(k);
        for (i, &x) in s.iter().enumerate() {
            t.push(x, i as u32);
        }
        let got = t.into_sorted();
        let want = reference(&s, k);
        prop_assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            prop_assert!(g.id == w.id && (g.score == w.score || (g.score.is_nan() && w.score.is_nan())), "{got:?} vs {want:?}");
        }
    }
}

/// A quantiser with seeded random centroids (the properties hold for any codebook).
fn quantizer(m: usize, dsub: usize, seed: u64) -> ProductQuantizer {
    let mut x = seed | 1;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        (x >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    };
    let centroids = (0..m * KSUB * dsub).map(|_| next()).collect();
    ProductQuantizer { d: m * dsub, m, dsub, centroids }
}

proptest! {
    #![proptest_config(config(300))]

    /// For every subspace, the code's centroid is at least as close to the vector as any other
    /// of the 256, and the ADC score of the code is the decoded vector's inner product with the query.
    #[test]
    fn pq_encodes_to_the_nearest_centroids(m in 1usize..5, dsub in 1usize..5, seed in any::<u64>(), v in prop::collection::vec(-1.5f32..1.5, 32), q in prop::collection::vec(-1.0f32..1.0, 32)) {
        let pq = quantizer(m, dsub, seed);
        let d = m * dsub;
        let (x, q) = (&v[..d], &q[..d]);
        let code = pq.encode(x);
        prop_assert_eq!(code.len(), m);
        let dec = pq.decode(&code);
        for j in 0..m {
            let sub = |y: &[f32]| -> f32 { (0..dsub).map(|t| (x[j * dsub + t] - y[t]).powi(2)).sum() };
            let mine = sub(&dec[j * dsub..(j + 1) * dsub]);
            for c in 0..KSUB {
                let cen = &pq.centroids[(j * KSUB + c) * dsub..(j * KSUB + c + 1) * dsub];
                prop_assert!(mine <= sub(cen) + 1e-6, "subspace {j}: centroid {} at {mine}, centroid {c} at {}", code[j], sub(cen));
            }
        }
        let mut table = Vec::new();
        pq.table(q, Metric::InnerProduct, &mut table);
        let ip: f32 = q.iter().zip(&dec).map(|(a, b)| a * b).sum();
        prop_assert!((adc(&table, &code) - ip).abs() < 1e-4, "adc {} vs decoded {ip}", adc(&table, &code));
        pq.table(q, Metric::L2, &mut table);
        let l2: f32 = q.iter().zip(&dec).map(|(a, b)| (a - b).powi(2)).sum();
        prop_assert!((adc(&table, &code) + l2).abs() < 1e-4, "adc {} vs -|q - decoded|^2 {}", adc(&table, &code), -l2);
    }
}
