//! Matching: planted correspondences, kernels agree, quantised descriptors, edge cases.

use ndarray::{s, Array2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vpr_verify::matching::{match_descriptors, matches_from_top2, top2, top2_int8, top2_int8_portable, Int8Db, Kernel, MatchConfig, PackedQuery};
use vpr_verify::quant::{quantize_i8, to_f16, DbDescriptors, I8Scale};
use vpr_verify::synth::{perturb, random_unit};
use vpr_verify::VerifyError;

/// `n_common` database descriptors re-observed by the query with noise, plus distractors on
/// both sides; the query rows are shuffled. Returns (query, db, planted (query, db) pairs).
fn planted(n_common: usize, n_q: usize, n_db: usize, noise: f32, seed: u64) -> (Array2<f32>, Array2<f32>, Vec<(usize, usize)>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let db = random_unit(&mut rng, n_db, 64);
    let common = perturb(&mut rng, &db.slice(s![..n_common, ..]).to_owned(), noise);
    let extra = random_unit(&mut rng, n_q - n_common, 64);
    let mut perm: Vec<usize> = (0..n_q).collect();
    for i in (1..n_q).rev() {
        perm.swap(i, rng.random_range(0..=i));
    }
    let mut q = Array2::zeros((n_q, 64));
    let mut pairs = Vec::new();
    for (src, &dst) in perm.iter().enumerate() {
        if src < n_common {
            q.row_mut(dst).assign(&common.row(src));
            pairs.push((dst, src));
        } else {
            q.row_mut(dst).assign(&extra.row(src - n_common));
        }
    }
    pairs.sort();
    (q, db, pairs)
}

fn pairs_of(m: &[vpr_verify::Correspondence]) -> Vec<(usize, usize)> {
    m.iter().map(|m| (m.query as usize, m.db as usize)).collect()
}

#[test]
fn finds_planted_correspondences() {
    let (q, db, truth) = planted(500, 1000, 1000, 0.5, 1);
    let m = match_descriptors(q.view(), &DbDescriptors::F32(db.clone()), &MatchConfig::default()).unwrap();
    let got = pairs_of(&m);
    let tp = got.iter().filter(|p| truth.binary_search(p).is_ok()).count();
    eprintln!("{} matches, {tp} planted of {}", got.len(), truth.len());
    // Noise 0.5 (cosine ~0.89 to the original) vs random 64-D vectors (best ~0.45): every
    // planted pair is found and nothing else survives the mutual + ratio tests.
    assert_eq!(tp, truth.len());
    // A couple of random pairs can pass both tests by chance (ratio ~0.98 is typical for them).
    assert!(got.len() - tp <= 5, "{} spurious", got.len() - tp);
    for x in &m {
        let exact: f32 = q.row(x.query as usize).dot(&db.row(x.db as usize));
        assert!((x.similarity - exact).abs() < 1e-5);
        assert!(x.ratio >= 0.0 && x.ratio < 0.9);
    }
}

#[test]
fn kernels_agree_on_awkward_sizes() {
    for &(nq, nd, d) in &[(1, 1, 8), (37, 53, 64), (16, 8, 40), (100, 7, 112), (33, 250, 64), (257, 129, 3)] {
        let mut rng = ChaCha8Rng::seed_from_u64((nq * 1000 + nd) as u64);
        let q = random_unit(&mut rng, nq, d);
        let db = random_unit(&mut rng, nd, d);
        let pq = PackedQuery::new(q.view()).unwrap();
        let flat: Vec<f32> = db.iter().copied().collect();
        let a = top2(&pq, &flat, nd, Kernel::Auto);
        let b = top2(&pq, &flat, nd, Kernel::Portable);
        let c = top2(&pq, &flat, nd, Kernel::Gemm);
        let sim = |i: usize, j: usize| q.row(i).dot(&db.row(j));
        for t in [&b, &c] {
            // Indices agree unless two similarities tie to rounding (summation orders differ).
            for i in 0..nq {
                assert!(a.q_arg[i] == t.q_arg[i] || (sim(i, a.q_arg[i] as usize) - sim(i, t.q_arg[i] as usize)).abs() < 1e-5, "{nq}x{nd}x{d} query {i}");
            }
            for j in 0..nd {
                assert!(a.db_arg[j] == t.db_arg[j] || (sim(a.db_arg[j] as usize, j) - sim(t.db_arg[j] as usize, j)).abs() < 1e-5, "{nq}x{nd}x{d} db {j}");
            }
            for (x, y) in a.q_best.iter().zip(&t.q_best).chain(a.q_second.iter().zip(&t.q_second)).chain(a.db_best.iter().zip(&t.db_best)) {
                assert!((x - y).abs() < 1e-5 || (x.is_infinite() && x == y), "{nq}x{nd}x{d}: {x} {y}");
            }
        }
        // Brute force reference.
        for i in 0..nq {
            let sims: Vec<f32> = (0..nd).map(|j| q.row(i).dot(&db.row(j))).collect();
            let best = sims.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            assert!((a.q_best[i] - best).abs() < 1e-5);
            assert!((sims[a.q_arg[i] as usize] - best).abs() < 1e-5);
        }
        let cfg = MatchConfig::default();
        if d >= 8 {
            assert_eq!(pairs_of(&matches_from_top2(&a, &cfg)), pairs_of(&matches_from_top2(&b, &cfg)));
        }
        // The int8 kernel (VNNI or portable) approximates the f32 similarities to ~1e-2.
        let mut i8db = Int8Db::default();
        i8db.fill(&DbDescriptors::F32(db.clone()), &mut Vec::new());
        let t8 = top2_int8(&pq, &i8db);
        // The SIMD int8 kernels (VNNI, AVX2) compute exact integer products: the same result
        // as the portable loop, to the bit.
        assert_eq!(t8, top2_int8_portable(&pq, &i8db), "{nq}x{nd}x{d}: int8 SIMD vs portable");
        for i in 0..nq {
            assert!((t8.q_best[i] - a.q_best[i]).abs() < 2e-2, "{nq}x{nd}x{d}: {} {}", t8.q_best[i], a.q_best[i]);
            assert!((sim(i, t8.q_arg[i] as usize) - a.q_best[i]).abs() < 4e-2);
        }
    }
}

#[test]
fn duplicates_fail_the_ratio_test_and_ties_are_deterministic() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let q = random_unit(&mut rng, 4, 64);
    // The database holds query 0 twice: no distinctive match for it.
    let mut db = random_unit(&mut rng, 10, 64);
    db.row_mut(2).assign(&q.row(0));
    db.row_mut(7).assign(&q.row(0));
    db.row_mut(5).assign(&q.row(1));
    let m = match_descriptors(q.view(), &DbDescriptors::F32(db.clone()), &MatchConfig::default()).unwrap();
    assert_eq!(pairs_of(&m), vec![(1, 5)]);
    // Without the ratio test the tie goes to the first database index.
    let cfg = MatchConfig { ratio: 1.0, mutual: false, ..Default::default() };
    let m = match_descriptors(q.view(), &DbDescriptors::F32(db), &cfg).unwrap();
    assert_eq!(m[0].db, 2);
    assert!(m[0].ratio == 1.0);
}

#[test]
fn quantised_descriptors_still_match() {
    let (q, db, truth) = planted(500, 1000, 1000, 0.7, 2);
    let f32m = pairs_of(&match_descriptors(q.view(), &DbDescriptors::F32(db.clone()), &MatchConfig::default()).unwrap());
    for (name, d, kernel) in [
        ("f16", DbDescriptors::F16(to_f16(db.view())), Kernel::Auto),
        ("i8 per-vector", DbDescriptors::I8(quantize_i8(db.view(), I8Scale::PerVector)), Kernel::Auto),
        ("i8 global", DbDescriptors::I8(quantize_i8(db.view(), I8Scale::Global)), Kernel::Auto),
        ("f16, Kernel::Int8", DbDescriptors::F16(to_f16(db.view())), Kernel::Int8),
        ("i8 per-vector, Kernel::Int8", DbDescriptors::I8(quantize_i8(db.view(), I8Scale::PerVector)), Kernel::Int8),
        ("i8 global, Kernel::Int8", DbDescriptors::I8(quantize_i8(db.view(), I8Scale::Global)), Kernel::Int8),
    ] {
        let cfg = MatchConfig { kernel, ..MatchConfig::default() };
        let m = pairs_of(&match_descriptors(q.view(), &d, &cfg).unwrap());
        let same = m.iter().filter(|p| f32m.contains(p)).count();
        let tp = m.iter().filter(|p| truth.binary_search(p).is_ok()).count();
        eprintln!("{name}: {} bytes, {} matches ({} as f32: {}), planted found {tp}/{}", d.bytes(), m.len(), same, f32m.len(), truth.len());
        assert!(same as f64 >= 0.995 * f32m.len() as f64, "{name}");
        assert!(m.len() as f64 <= 1.005 * f32m.len() as f64, "{name}");
        assert!(tp as f64 >= 0.99 * truth.len() as f64, "{name}");
    }
}

/// The accuracy cost of each storage format: similarity error against f32 and match agreement,
/// on 64-D random unit vectors (and real XFeat descriptors when the shared data is present).
#[test]
fn quantisation_accuracy() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let q = random_unit(&mut rng, 500, 64);
    let db = perturb(&mut rng, &q, 0.6);
    report(&q, &db, "random 64-D");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/reference-outputs");
    // Real XFeat descriptors (the shared reference outputs; the tests read ../shared/data).
    let real = vpr_data::npy::read::<f32>(&dir.join("xfeat_tokyo640x480_feats_raw.npy")).expect("shared reference outputs");
    {
        let (shape, data) = (real.0, real.1.into_iter().map(f64::from).collect::<Vec<f64>>());
        // (64, 60, 80) dense XFeat descriptors: every cell as a unit vector.
        let (c, h, w) = (shape[shape.len() - 3], shape[shape.len() - 2], shape[shape.len() - 1]);
        let mut x = Array2::from_shape_fn((h * w, c), |(i, k)| data[k * h * w + i] as f32);
        vpr_verify::quant::l2_normalize_rows(&mut x);
        let qq = x.slice(s![..2400, ..]).to_owned();
        let dd = perturb(&mut rng, &x.slice(s![..2400, ..]).to_owned(), 0.3);
        report(&qq, &dd, "XFeat dense cells (Tokyo query), 64-D");
    }
}

fn report(q: &Array2<f32>, db: &Array2<f32>, what: &str) {
    let cfg = MatchConfig::default();
    let exact = q.dot(&db.t());
    let base = pairs_of(&match_descriptors(q.view(), &DbDescriptors::F32(db.clone()), &cfg).unwrap());
    for (name, d) in [
        ("f16", DbDescriptors::F16(to_f16(db.view()))),
        ("i8/vector", DbDescriptors::I8(quantize_i8(db.view(), I8Scale::PerVector))),
        ("i8/global", DbDescriptors::I8(quantize_i8(db.view(), I8Scale::Global))),
    ] {
        let mut deq = Vec::new();
        d.to_f32_into(&mut deq);
        let deq = Array2::from_shape_vec(db.dim(), deq).unwrap();
        let approx = q.dot(&deq.t());
        let diff = &approx - &exact;
        let rms = (diff.iter().map(|v| (*v as f64).powi(2)).sum::<f64>() / diff.len() as f64).sqrt();
        let max = diff.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let m = pairs_of(&match_descriptors(q.view(), &d, &cfg).unwrap());
        let same = m.iter().filter(|p| base.contains(p)).count();
        eprintln!("{what:40} {name:10} {:>4} B/vector  sim error rms {rms:.2e} max {max:.2e}  matches {} vs f32 {} ({same} identical)", d.bytes() / db.nrows(), m.len(), base.len());
        assert!(max < if name == "f16" { 2e-3 } else { 2e-2 });
        // Kernel::Int8 also quantises the query (per vector).
        let cfg8 = MatchConfig { kernel: Kernel::Int8, ..cfg };
        let t = top2_int8(&PackedQuery::new(q.view()).unwrap(), &{
            let mut x = Int8Db::default();
            x.fill(&d, &mut Vec::new());
            x
        });
        let err: Vec<f64> = (0..q.nrows()).map(|i| (t.q_best[i] - exact[[i, t.q_arg[i] as usize]]) as f64).collect();
        let rms8 = (err.iter().map(|e| e * e).sum::<f64>() / err.len() as f64).sqrt();
        let m8 = pairs_of(&match_descriptors(q.view(), &d, &cfg8).unwrap());
        let same8 = m8.iter().filter(|p| base.contains(p)).count();
        eprintln!("{what:40} {name:10} Kernel::Int8: best-sim error rms {rms8:.2e}  matches {} vs f32 {} ({same8} identical)", m8.len(), base.len());
        assert!(same8 as f64 >= 0.99 * base.len() as f64);
    }
}

#[test]
fn edge_cases() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let q = random_unit(&mut rng, 10, 64);
    let cfg = MatchConfig::default();
    assert!(match_descriptors(q.view(), &DbDescriptors::F32(Array2::zeros((0, 64))), &cfg).unwrap().is_empty());
    assert!(match_descriptors(Array2::<f32>::zeros((0, 64)).view(), &DbDescriptors::F32(q.clone()), &cfg).unwrap().is_empty());
    assert!(matches!(match_descriptors(q.view(), &DbDescriptors::F32(random_unit(&mut rng, 5, 32)), &cfg), Err(VerifyError::Shape(_))));
    let mut bad = q.clone();
    bad[[3, 3]] = f32::NAN;
    assert!(matches!(match_descriptors(bad.view(), &DbDescriptors::F32(q.clone()), &cfg), Err(VerifyError::NonFinite(_))));
    assert!(matches!(match_descriptors(q.view(), &DbDescriptors::F32(bad), &cfg), Err(VerifyError::NonFinite(_))));
    // A single database vector: no second neighbour, ratio 0, the mutual best query matches.
    let one = q.slice(s![4..5, ..]).to_owned();
    let m = match_descriptors(q.view(), &DbDescriptors::F32(one), &cfg).unwrap();
    assert_eq!(pairs_of(&m), vec![(4, 0)]);
    assert_eq!(m[0].ratio, 0.0);
    // A similarity floor.
    let m = match_descriptors(q.view(), &DbDescriptors::F32(q.clone()), &MatchConfig { min_similarity: 1.5, ..cfg }).unwrap();
    assert!(m.is_empty());
}
