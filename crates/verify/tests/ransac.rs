//! Robust fitting: planted models with 50 % outliers and noise, degenerate inputs, determinism.

use vpr_verify::geometry::{sampson_error_sq, transfer_error_sq};
use vpr_verify::linalg::projective_distance;
use vpr_verify::ransac::{find_fundamental, find_homography, FundamentalSolver, RansacConfig, Scoring};
use vpr_verify::synth::{self, fundamental_error, homography_error, mask_quality};
use vpr_verify::VerifyError;

fn cfg() -> RansacConfig {
    RansacConfig { threshold: 3.0, ..RansacConfig::default() }
}

#[test]
fn recovers_planted_homography_with_half_outliers() {
    for seed in 0..10 {
        let p = synth::planted_homography(200, 200, 0.5, seed);
        let r = find_homography(&p.x1, &p.x2, &cfg(), None).unwrap();
        let err = homography_error(&r.model, &p);
        let oracle = homography_error(&oracle_homography(&p), &p);
        let (prec, rec) = mask_quality(&r.inliers, &p.is_inlier);
        eprintln!("seed {seed}: H err {err:.3} px (oracle {oracle:.3}), inliers {} precision {prec:.3} recall {rec:.3}, {} iterations, {} LO", r.num_inliers, r.iterations, r.lo_runs);
        // Within 15 % of the least-squares fit on exactly the planted inliers (~0.1-0.2 px).
        assert!(err <= 1.15 * oracle + 0.01 && err < 0.3, "seed {seed}: mean transfer error {err}, oracle {oracle}");
        assert_eq!((prec, rec), (1.0, 1.0), "seed {seed}");
    }
}

#[test]
fn recovers_planted_homography_noise_free_exactly() {
    let p = synth::planted_homography(100, 100, 0.0, 7);
    let r = find_homography(&p.x1, &p.x2, &cfg(), None).unwrap();
    assert!(homography_error(&r.model, &p) < 1e-6);
    assert_eq!(r.inliers, p.is_inlier);
}

#[test]
fn recovers_planted_fundamental_with_half_outliers() {
    let (mut sum, mut sum_oracle) = (0.0, 0.0);
    for seed in 0..10 {
        let p = synth::planted_fundamental(200, 200, 0.5, seed);
        for solver in [FundamentalSolver::SevenPoint, FundamentalSolver::EightPoint] {
            let r = find_fundamental(&p.x1, &p.x2, &cfg(), solver, None).unwrap();
            let err = fundamental_error(&r.model, &p);
            let oracle = fundamental_error(&oracle_fundamental(&p), &p);
            let (prec, rec) = mask_quality(&r.inliers, &p.is_inlier);
            eprintln!("seed {seed} {solver:?}: F err {err:.3} px (oracle {oracle:.3}), inliers {} precision {prec:.3} recall {rec:.3}, {} iterations", r.num_inliers, r.iterations);
            // Noise 0.5 px: the true correspondences lie within a fifth of a pixel of the
            // recovered epipolar geometry (the Sampson fit on the planted inliers: 0.06-0.11).
            assert!(err < 0.2, "seed {seed}: mean Sampson error of true correspondences {err}, oracle {oracle}");
            sum += err;
            sum_oracle += oracle;
            // An outlier is within 3 px of its epipolar line with probability ~1 %: allow a few.
            assert!(rec >= 0.995 && prec >= 0.95, "seed {seed}: precision {prec} recall {rec}");
        }
    }
    // On average close to fitting the planted inliers directly (measured: 0.102 vs 0.079 px).
    eprintln!("mean error {:.4} px, oracle {:.4} px", sum / 20.0, sum_oracle / 20.0);
    assert!(sum / 20.0 <= 1.4 * sum_oracle / 20.0);
}

#[test]
fn recovers_planted_fundamental_noise_free_exactly() {
    let p = synth::planted_fundamental(100, 100, 0.0, 3);
    // Without refinement the best minimal model is exact.
    let exact = RansacConfig { local_optimization: false, final_irls_iterations: 0, ..cfg() };
    let r = find_fundamental(&p.x1, &p.x2, &exact, FundamentalSolver::SevenPoint, None).unwrap();
    assert!(fundamental_error(&r.model, &p) < 1e-6, "{}", fundamental_error(&r.model, &p));
    assert!(projective_distance(&r.model, &p.model) < 1e-6);
    assert!(r.model.det().abs() < 1e-12);
    // With it, the five outliers that fall within 3 px of their epipolar lines pull slightly
    // (the marginalised weights are soft): still far below a pixel.
    let r = find_fundamental(&p.x1, &p.x2, &cfg(), FundamentalSolver::SevenPoint, None).unwrap();
    assert!(fundamental_error(&r.model, &p) < 0.05, "{}", fundamental_error(&r.model, &p));
    assert!(p.is_inlier.iter().zip(&r.inliers).all(|(t, m)| !t || *m));
}

/// Least-squares (transfer-error) homography on exactly the planted inliers.
fn oracle_homography(p: &synth::PlantedPairs) -> vpr_verify::Mat3 {
    let (a, b): (Vec<_>, Vec<_>) = (0..p.x1.len()).filter(|&i| p.is_inlier[i]).map(|i| (p.x1[i], p.x2[i])).unzip();
    vpr_verify::geometry::homography_refine(&a, &b, None, 10).unwrap()
}

/// Sampson-error fundamental matrix on exactly the planted inliers.
fn oracle_fundamental(p: &synth::PlantedPairs) -> vpr_verify::Mat3 {
    let (a, b): (Vec<_>, Vec<_>) = (0..p.x1.len()).filter(|&i| p.is_inlier[i]).map(|i| (p.x1[i], p.x2[i])).unzip();
    vpr_verify::geometry::fundamental_refine(&a, &b, None, 10).unwrap()
}

#[test]
fn every_scoring_and_sampler_works() {
    let p = synth::planted_homography(150, 150, 0.5, 11);
    let order: Vec<usize> = (0..p.x1.len()).collect();
    for scoring in [Scoring::Ransac, Scoring::Msac, Scoring::Magsac] {
        for (lo, inner) in [(false, 0), (true, 0), (true, 10)] {
            for prosac in [false, true] {
                let c = RansacConfig { scoring, local_optimization: lo, lo_inner_iterations: inner, prosac, ..cfg() };
                let r = find_homography(&p.x1, &p.x2, &c, Some(&order)).unwrap();
                let err = homography_error(&r.model, &p);
                let (prec, rec) = mask_quality(&r.inliers, &p.is_inlier);
                assert!(err < 0.5 && rec > 0.99 && prec > 0.99, "{scoring:?} lo {lo} inner {inner} prosac {prosac}: {err} {prec} {rec}");
            }
        }
    }
}

#[test]
fn seeds_make_results_deterministic() {
    let p = synth::planted_fundamental(100, 150, 1.0, 5);
    let c = RansacConfig { seed: 42, ..cfg() };
    let a = find_fundamental(&p.x1, &p.x2, &c, FundamentalSolver::SevenPoint, None).unwrap();
    let b = find_fundamental(&p.x1, &p.x2, &c, FundamentalSolver::SevenPoint, None).unwrap();
    assert_eq!(a, b);
    let h = synth::planted_homography(100, 150, 1.0, 5);
    let a = find_homography(&h.x1, &h.x2, &c, None).unwrap();
    let b = find_homography(&h.x1, &h.x2, &c, None).unwrap();
    assert_eq!(a, b);
    // Another seed draws other samples but finds the same structure.
    let d = find_homography(&h.x1, &h.x2, &RansacConfig { seed: 43, ..c.clone() }, None).unwrap();
    assert!((homography_error(&a.model, &h) - homography_error(&d.model, &h)).abs() < 0.1);
    let (pa, ra) = mask_quality(&a.inliers, &h.is_inlier);
    let (pd, rd) = mask_quality(&d.inliers, &h.is_inlier);
    eprintln!("seed 42: precision {pa:.3} recall {ra:.3}; seed 43: {pd:.3} {rd:.3}");
    assert!((pa - pd).abs() < 0.05 && (ra - rd).abs() < 0.05);
}

#[test]
fn inlier_mask_agrees_with_threshold() {
    let p = synth::planted_homography(120, 80, 1.0, 9);
    let r = find_homography(&p.x1, &p.x2, &cfg(), None).unwrap();
    for i in 0..p.x1.len() {
        let e = transfer_error_sq(&r.model, p.x1[i], p.x2[i]).sqrt();
        // The mask is evaluated on normalised coordinates: agree up to rounding at the border.
        if (e - 3.0).abs() > 1e-6 {
            assert_eq!(r.inliers[i], e < 3.0, "point {i}: error {e}");
        }
    }
    assert_eq!(r.num_inliers, r.inliers.iter().filter(|&&b| b).count());
    let f = synth::planted_fundamental(120, 80, 1.0, 9);
    let r = find_fundamental(&f.x1, &f.x2, &cfg(), FundamentalSolver::SevenPoint, None).unwrap();
    for i in 0..f.x1.len() {
        let e = sampson_error_sq(&r.model, f.x1[i], f.x2[i]).sqrt();
        if (e - 3.0).abs() > 1e-6 {
            assert_eq!(r.inliers[i], e < 3.0, "point {i}: error {e}");
        }
    }
}

#[test]
fn degenerate_inputs_are_errors() {
    let c = cfg();
    // Too few.
    let few = vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
    assert!(matches!(find_homography(&few, &few, &c, None), Err(VerifyError::TooFewPoints { needed: 4, got: 3 })));
    assert!(matches!(find_fundamental(&few, &few, &c, FundamentalSolver::SevenPoint, None), Err(VerifyError::TooFewPoints { .. })));
    // Mismatched lengths.
    let a: Vec<[f64; 2]> = (0..10).map(|i| [i as f64, (i * i) as f64]).collect();
    assert!(matches!(find_homography(&a, &a[..9], &c, None), Err(VerifyError::Shape(_))));
    // All points identical.
    let same = vec![[5.0, 5.0]; 50];
    assert!(find_homography(&same, &same, &c, None).is_err());
    assert!(find_fundamental(&same, &same, &c, FundamentalSolver::SevenPoint, None).is_err());
    // All points on one line: no homography sample is valid.
    let line: Vec<[f64; 2]> = (0..60).map(|i| [i as f64 * 7.0, 3.0 + i as f64 * 2.0]).collect();
    assert!(matches!(find_homography(&line, &line, &c, None), Err(VerifyError::NoModel { .. })));
    // Non-finite.
    let mut nan = a.clone();
    nan[3][1] = f64::NAN;
    assert!(matches!(find_homography(&nan, &a, &c, None), Err(VerifyError::NonFinite(_))));
    // Bad configuration.
    let bad = RansacConfig { threshold: -1.0, ..cfg() };
    let p = synth::planted_homography(20, 0, 0.0, 1);
    assert!(matches!(find_homography(&p.x1, &p.x2, &bad, None), Err(VerifyError::Config(_))));
    // Bad PROSAC order.
    assert!(matches!(find_homography(&p.x1, &p.x2, &cfg(), Some(&[0, 1])), Err(VerifyError::Shape(_))));
}

#[test]
fn pure_outliers_do_not_panic() {
    for seed in 0..5 {
        let p = synth::planted_homography(0, 300, 0.0, seed);
        // Either a (weak) model or an error value: never a panic.
        if let Ok(r) = find_homography(&p.x1, &p.x2, &cfg(), None) {
            assert!(r.num_inliers < 30, "{}", r.num_inliers);
            assert_eq!(r.iterations, cfg().max_iterations);
        }
        let _ = find_fundamental(&p.x1, &p.x2, &cfg(), FundamentalSolver::SevenPoint, None);
    }
}

#[test]
fn prosac_finds_a_model_faster_when_the_order_is_informative() {
    // 15 % inliers: uniform sampling needs ~13,600 samples at 0.999 confidence; with the
    // inliers ranked first PROSAC stops far earlier.
    let p = synth::planted_homography(60, 340, 0.5, 21);
    let mut order: Vec<usize> = (0..p.x1.len()).collect();
    order.sort_by_key(|&i| !p.is_inlier[i]);
    let c = RansacConfig { max_iterations: 20000, ..cfg() };
    let r = find_homography(&p.x1, &p.x2, &c, Some(&order)).unwrap();
    let (prec, rec) = mask_quality(&r.inliers, &p.is_inlier);
    assert!(rec > 0.99 && prec > 0.95, "{prec} {rec}");
    let u = find_homography(&p.x1, &p.x2, &RansacConfig { prosac: false, ..c }, None).unwrap();
    eprintln!("PROSAC {} iterations, uniform {}", r.iterations, u.iterations);
    assert!(r.iterations * 5 < u.iterations);
}
