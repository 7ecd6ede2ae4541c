//! Minimal and least-squares solvers on exact and noisy data, error functions, degeneracies.

use vpr_verify::geometry::*;
use vpr_verify::linalg::{projective_distance, Mat3};
use vpr_verify::synth;
use vpr_verify::VerifyError;

#[test]
fn four_point_homography_is_exact() {
    let p = synth::planted_homography(4, 0, 0.0, 3);
    let x1: [Point2; 4] = [[100.0, 100.0], [500.0, 120.0], [520.0, 400.0], [80.0, 380.0]];
    let x2: [Point2; 4] = std::array::from_fn(|i| {
        let v = p.model.mul_vec([x1[i][0], x1[i][1], 1.0]);
        [v[0] / v[2], v[1] / v[2]]
    });
    let h = homography_4pt(&x1, &x2).unwrap();
    assert!(projective_distance(&h, &p.model) < 1e-9);
    for i in 0..4 {
        assert!(transfer_error_sq(&h, x1[i], x2[i]) < 1e-16);
    }
    assert!((h.0[2][2] - 1.0).abs() < 1e-12);
}

#[test]
fn dlt_least_squares_on_noise_free_and_noisy_points() {
    let p = synth::planted_homography(50, 0, 0.0, 4);
    let h = homography_dlt(&p.x1, &p.x2, None).unwrap();
    assert!(projective_distance(&h, &p.model) < 1e-9);
    let p = synth::planted_homography(300, 0, 1.0, 4);
    let h = homography_dlt(&p.x1, &p.x2, None).unwrap();
    let hr = homography_refine(&p.x1, &p.x2, None, 5).unwrap();
    let (e, er) = (synth::homography_error(&h, &p), synth::homography_error(&hr, &p));
    assert!(e < 0.3 && er < 0.3, "{e} {er}");
    // Zero weights remove points: a gross outlier with weight 0 changes nothing (noise-free
    // data, so the different normalisation does not matter either).
    let p = synth::planted_homography(50, 0, 0.0, 4);
    let mut x2 = p.x2.clone();
    x2[0] = [1000.0, -500.0];
    let mut w = vec![1.0; x2.len()];
    w[0] = 0.0;
    let hw = homography_dlt(&p.x1, &x2, Some(&w)).unwrap();
    let mut w1 = w.clone();
    w1.remove(0);
    let h0 = homography_dlt(&p.x1[1..], &p.x2[1..], Some(&w1)).unwrap();
    assert!(projective_distance(&hw, &h0) < 1e-9, "{}", projective_distance(&hw, &h0));
}

#[test]
fn symmetric_transfer_error_is_zero_on_exact_points() {
    let p = synth::planted_homography(20, 0, 0.0, 5);
    let hi = p.model.inverse().unwrap();
    for i in 0..20 {
        assert!(symmetric_transfer_error_sq(&p.model, &hi, p.x1[i], p.x2[i]) < 1e-16);
    }
    // A 3-4-5 offset in image 2 gives a forward error of exactly 5 px.
    let e = transfer_error_sq(&Mat3::IDENTITY, [10.0, 10.0], [13.0, 14.0]);
    assert!((e - 25.0).abs() < 1e-12);
}

#[test]
fn eight_and_seven_point_fundamental_are_exact() {
    let p = synth::planted_fundamental(30, 0, 0.0, 8);
    let f = fundamental_8pt(&p.x1, &p.x2, None).unwrap();
    assert!(projective_distance(&f, &p.model) < 1e-8, "{}", projective_distance(&f, &p.model));
    assert!(f.det().abs() < 1e-14);
    assert!(synth::fundamental_error(&f, &p) < 1e-7);
    let x1: [Point2; 7] = std::array::from_fn(|i| p.x1[i]);
    let x2: [Point2; 7] = std::array::from_fn(|i| p.x2[i]);
    let sols = fundamental_7pt(&x1, &x2).unwrap();
    assert!(!sols.is_empty() && sols.len() <= 3);
    let best = sols.iter().map(|f| projective_distance(f, &p.model)).fold(f64::INFINITY, f64::min);
    assert!(best < 1e-7, "{best}");
    for f in &sols {
        assert!(f.det().abs() < 1e-10 * f.frobenius().powi(3));
        for i in 0..7 {
            assert!(sampson_error_sq(f, x1[i], x2[i]) < 1e-14);
        }
    }
}

#[test]
fn rank2_and_refined_fundamental_on_noisy_points() {
    let p = synth::planted_fundamental(300, 0, 1.0, 9);
    let f = fundamental_8pt(&p.x1, &p.x2, None).unwrap();
    let fr = fundamental_refine(&p.x1, &p.x2, None, 5).unwrap();
    assert!(f.det().abs() < 1e-12 && fr.det().abs() < 1e-12);
    let (e, er) = (synth::fundamental_error(&f, &p), synth::fundamental_error(&fr, &p));
    eprintln!("8-point {e:.3} px, Sampson-reweighted {er:.3} px");
    assert!(er < 0.35 && er <= e * 1.05, "{e} {er}");
    // Sampson vs symmetric epipolar distance: both vanish on exact data, ordered otherwise.
    let s = sampson_error_sq(&fr, p.x1[0], p.x2[0]);
    let d = symmetric_epipolar_distance_sq(&fr, p.x1[0], p.x2[0]);
    assert!(s <= d + 1e-12);
}

#[test]
fn degenerate_geometry_is_an_error() {
    let line: [Point2; 4] = [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [5.0, 3.0]];
    let ok: [Point2; 4] = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]];
    assert!(matches!(homography_4pt(&line, &ok), Err(VerifyError::Degenerate(_))));
    assert!(matches!(homography_4pt(&ok, &line), Err(VerifyError::Degenerate(_))));
    let col: Vec<Point2> = (0..20).map(|i| [i as f64, 2.0 * i as f64 + 1.0]).collect();
    assert!(matches!(homography_dlt(&col, &col, None), Err(VerifyError::Degenerate(_))));
    assert!(matches!(fundamental_8pt(&col[..7], &col[..7], None), Err(VerifyError::TooFewPoints { needed: 8, got: 7 })));
    let same = vec![[3.0, 4.0]; 10];
    assert!(fundamental_8pt(&same, &same, None).is_err());
    let mut nan = col.clone();
    nan[0][0] = f64::INFINITY;
    assert!(matches!(homography_dlt(&nan, &col, None), Err(VerifyError::NonFinite(_))));
    assert!(matches!(homography_dlt(&col, &col[..5], None), Err(VerifyError::Shape(_))));
    assert!(matches!(homography_dlt(&col, &col, Some(&[1.0; 3])), Err(VerifyError::Shape(_))));
    let seven = [[0.0, 0.0]; 7];
    assert!(fundamental_7pt(&seven, &seven).is_err());
}

#[test]
fn normalizer_round_trips_models() {
    let p = synth::planted_homography(40, 0, 0.0, 2);
    let nz = Normalizer::fit(&p.x1, &p.x2).unwrap();
    let hn = nz.normalize_homography(&p.model);
    let back = nz.denormalize_homography(&hn);
    assert!(projective_distance(&back, &p.model) < 1e-12);
    // Mean distance to the centroid is sqrt(2) over both images.
    let mean: f64 = p.x1.iter().map(|&q| nz.apply1(q)).chain(p.x2.iter().map(|&q| nz.apply2(q))).map(|q| (q[0] * q[0] + q[1] * q[1]).sqrt()).sum::<f64>() / 80.0;
    assert!((mean - std::f64::consts::SQRT_2).abs() < 1e-12);
}
