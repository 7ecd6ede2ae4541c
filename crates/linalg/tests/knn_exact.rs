//! Every path (instruction set x tiled/streaming x thread count x chunking) against brute force.
//!
//! The reference scores in f64 and ranks by (score desc, id asc). Random real-valued data has no
//! near-ties at f32 precision, so ids must match exactly and scores to rounding. Small-integer
//! data makes every dot product exact in f32 whatever the summation order, so there the scores
//! must match bit for bit and the many exact ties must be broken by lower id.

use half::f16;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vpr_linalg::knn::{search_ip, search_ip_f16, search_ip_f16_opts, search_ip_opts, Isa, Options, Path};

fn uniform(len: usize, seed: u64) -> Vec<f32> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..len).map(|_| r.random_range(-1.0f32..1.0)).collect()
}

fn small_ints(len: usize, seed: u64) -> Vec<f32> {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    (0..len).map(|_| r.random_range(-2i32..=2) as f32).collect()
}

/// (scores, ids) of the reference, nq x k, padded with (-inf, -1).
fn brute(q: &[f32], nq: usize, db: &[f32], n: usize, d: usize, k: usize) -> (Vec<f64>, Vec<i64>) {
    let mut s_out = Vec::new();
    let mut i_out = Vec::new();
    for qi in 0..nq {
        let qv = &q[qi * d..(qi + 1) * d];
        let mut all: Vec<(f64, i64)> = (0..n)
            .map(|i| (db[i * d..(i + 1) * d].iter().zip(qv).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>(), i as i64))
            .filter(|x| !x.0.is_nan())
            .collect();
        all.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap().then(a.1.cmp(&b.1)));
        for j in 0..k {
            let (s, i) = all.get(j).copied().unwrap_or((f64::NEG_INFINITY, -1));
            s_out.push(s);
            i_out.push(i);
        }
    }
    (s_out, i_out)
}

fn isas() -> Vec<Isa> {
    [Isa::Avx512, Isa::Avx2, Isa::Scalar].into_iter().filter(|i| i.supported()).collect()
}

fn pool(t: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new().num_threads(t).build().unwrap()
}

/// Runs every option combination on one case and checks it against the reference.
#[allow(clippy::too_many_arguments)]
fn check_all(q: &[f32], nq: usize, db: &[f32], n: usize, d: usize, k: usize, exact_scores: bool, what: &str) {
    let dbh: Vec<f16> = db.iter().map(|&x| f16::from_f32(x)).collect();
    let dbw: Vec<f32> = dbh.iter().map(|x| x.to_f32()).collect();
    let (rs, ri) = brute(q, nq, db, n, d, k);
    let (rsh, rih) = brute(q, nq, &dbw, n, d, k);
    for threads in [1, 2, 3] {
        let p = pool(threads);
        for isa in isas() {
            for path in [Path::Auto, Path::Stream, Path::Tiled] {
                for chunk_rows in [0, 1, 13, 50] {
                    let o = Options { isa, path, chunk_rows };
                    let tag = format!("{what}: n={n} d={d} nq={nq} k={k} threads={threads} {o:?}");
                    let (s, i) = p.install(|| search_ip_opts(q, nq, db, n, d, k, o));
                    compare(&s, &i, &rs, &ri, exact_scores, &tag);
                    let (s, i) = p.install(|| search_ip_f16_opts(q, nq, &dbh, n, d, k, o));
                    compare(&s, &i, &rsh, &rih, exact_scores, &format!("{tag} f16"));
                }
            }
        }
    }
}

fn compare(s: &[f32], i: &[i64], rs: &[f64], ri: &[i64], exact_scores: bool, tag: &str) {
    assert_eq!(i, ri, "ids differ: {tag}");
    assert_eq!(s.len(), rs.len(), "{tag}");
    for (j, (&a, &b)) in s.iter().zip(rs).enumerate() {
        assert!(!a.is_nan(), "NaN score at {j}: {tag}");
        if b == f64::NEG_INFINITY {
            assert_eq!(a, f32::NEG_INFINITY, "missing result score at {j}: {tag}");
        } else if exact_scores {
            assert_eq!(a as f64, b, "score {j}: {tag}");
        } else {
            assert!((a as f64 - b).abs() <= 1e-5 * (1.0 + b.abs()), "score {j}: {a} vs {b}: {tag}");
        }
    }
}

#[test]
fn random_data_all_shapes() {
    // n around tile (12), chunk and lane boundaries; d not a multiple of the vector width; nq on
    // both sides of the streaming limit and of the 16/32-query groups.
    for &(n, d, nq) in &[(1usize, 8usize, 1usize), (11, 3, 5), (12, 16, 6), (13, 17, 33), (300, 40, 1), (301, 32, 4), (257, 64, 31), (1000, 24, 70)] {
        let db = uniform(n * d, 1 + n as u64);
        let q = uniform(nq * d, 2 + nq as u64);
        check_all(&q, nq, &db, n, d, 10, false, "uniform");
    }
}

#[test]
fn k_larger_than_n() {
    let (n, d) = (7, 20);
    let db = uniform(n * d, 3);
    for nq in [1, 9] {
        let q = uniform(nq * d, 4);
        check_all(&q, nq, &db, n, d, 12, false, "k>n");
        let (s, i) = search_ip(&q, nq, &db, n, d, 12);
        assert_eq!(&i[7..12], &[-1; 5]);
        assert!(s[7..12].iter().all(|&x| x == f32::NEG_INFINITY));
    }
}

#[test]
fn ties_broken_by_lower_id() {
    // Five values per coordinate: many exactly equal scores, and every product exact in f32.
    for &(n, d, nq, k) in &[(500usize, 4usize, 3usize, 20usize), (500, 5, 40, 25), (97, 33, 17, 50)] {
        let db = small_ints(n * d, 10 + d as u64);
        let q = small_ints(nq * d, 11 + d as u64);
        check_all(&q, nq, &db, n, d, k, true, "ties");
    }
    // Duplicated vectors: identical scores, so the lower id must come first.
    let d = 24;
    let base = uniform(5 * d, 12);
    let db: Vec<f32> = (0..60).flat_map(|i| base[(i % 5) * d..(i % 5 + 1) * d].to_vec()).collect();
    let q = uniform(8 * d, 13);
    let (_, ids) = search_ip(&q, 8, &db, 60, d, 12);
    for qi in 0..8 {
        let row = &ids[qi * 12..(qi + 1) * 12];
        assert!(row.windows(2).all(|w| w[0] % 5 != w[1] % 5 || w[0] < w[1]), "{row:?}");
        assert_eq!(row[0] % 5, row[11] % 5);
        assert_eq!(row, (0..12).map(|j| row[0] % 5 + 5 * j).collect::<Vec<_>>());
    }
}

#[test]
fn nan_rows_are_never_returned() {
    let (n, d) = (40, 16);
    let mut db = uniform(n * d, 20);
    for bad in [0usize, 5, 17, 39] {
        db[bad * d + 3] = f32::NAN;
    }
    for nq in [1, 7] {
        let q = uniform(nq * d, 21);
        check_all(&q, nq, &db, n, d, 40, false, "nan");
        let (s, i) = search_ip(&q, nq, &db, n, d, 40);
        assert!(s.iter().all(|x| !x.is_nan()));
        assert!(!i.iter().any(|&x| [0, 5, 17, 39].contains(&x)));
        assert_eq!(i.iter().filter(|&&x| x == -1).count(), 4 * nq);
    }
}

#[test]
fn degenerate_sizes() {
    let q = uniform(3 * 8, 30);
    let db = uniform(10 * 8, 31);
    assert_eq!(search_ip(&q, 0, &db, 10, 8, 5), (vec![], vec![]));
    assert_eq!(search_ip(&q, 3, &db, 10, 8, 0), (vec![], vec![]));
    let (s, i) = search_ip(&q, 3, &db, 0, 8, 2);
    assert_eq!(i, vec![-1; 6]);
    assert!(s.iter().all(|&x| x == f32::NEG_INFINITY));
    // d = 0: every score is 0, so the lowest ids win.
    let (s, i) = search_ip(&[], 2, &[], 5, 0, 3);
    assert_eq!(i, vec![0, 1, 2, 0, 1, 2]);
    assert_eq!(s, vec![0.0; 6]);
}

#[test]
fn f16_matches_widened_f32() {
    let (n, d, nq) = (2000, 64, 50);
    let db = uniform(n * d, 40);
    let q = uniform(nq * d, 41);
    let dbh: Vec<f16> = db.iter().map(|&x| f16::from_f32(x)).collect();
    let dbw: Vec<f32> = dbh.iter().map(|x| x.to_f32()).collect();
    for nq in [1, nq] {
        // Same kernel, same order of operations: bit-identical.
        assert_eq!(search_ip_f16(&q, nq, &dbh, n, d, 10), search_ip(&q, nq, &dbw, n, d, 10));
    }
}
