use ndarray::{array, Array2, Array3};

use super::{assert_close, features, norm, normal, rng};
use vpr_linalg::Codebook;
use crate::local::LocalFeatures;
use crate::methods::*;
use vpr_linalg::pca::PcaConfig;

/// Codebook c0 = (0, 0), c1 = (4, 0).
fn two_words() -> Codebook {
    Codebook::new(array![[0.0, 0.0], [4.0, 0.0]]).expect("codebook")
}

/// VLAD written out by hand.
///
/// Features x1 = (1, 2), x2 = (0, -1) are nearest to c0 (squared distances
/// 5 vs 13 and 1 vs 17); x3 = (3, 3) is nearest to c1 (10 vs 18).
/// Residual sums: word 0: (1, 2) + (0, -1) = (1, 1); word 1: (3, 3) - (4, 0)
/// = (-1, 3).
/// Intra-normalisation: (1, 1)/√2 and (-1, 3)/√10.
/// Signed square root: (2^-1/4, 2^-1/4) and (-10^-1/4, √3 · 10^-1/4).
/// Squared norm: 2 · 2^-1/2 + (1 + 3) · 10^-1/2 = √2 + 4/√10; divide by its
/// square root.
#[test]
fn vlad_hand_computation() {
    let f = features(&[&[1.0, 2.0], &[0.0, -1.0], &[3.0, 3.0]], &[(1.0, 1.0), (2.0, 2.0), (3.0, 3.0)], (10, 10));
    let cb = two_words();
    let raw = vlad(&f, &cb, VladNorm::none()).expect("raw vlad");
    assert_eq!(raw, vec![1.0, 1.0, -1.0, 3.0]);

    let a = 2f32.powf(-0.25);
    let b = 10f32.powf(-0.25);
    let unnormalised = [a, a, -b, 3f32.sqrt() * b];
    let z = (2f32.sqrt() + 4.0 / 10f32.sqrt()).sqrt();
    let expected: Vec<f32> = unnormalised.iter().map(|v| v / z).collect();
    let v = vlad(&f, &cb, VladNorm::default()).expect("vlad");
    assert_close(&v, &expected, 1e-6, "vlad");
    assert_close(&v, &[0.513_743, 0.513_743, -0.343_561, 0.595_065], 1e-5, "vlad literal");

    // Each step alone: intra + L2 (NetVLAD's normalisation).
    let nv = vlad(&f, &cb, VladNorm::netvlad()).expect("netvlad norm");
    let r2 = std::f32::consts::FRAC_1_SQRT_2;
    let r10 = 1.0 / 10f32.sqrt();
    let s = 2f32.sqrt();
    assert_close(&nv, &[r2 / s, r2 / s, -r10 / s, 3.0 * r10 / s], 1e-6, "intra + l2");
}

/// An empty feature set pools to the zero vector (no NaN) for every method.
#[test]
fn empty_features_give_zero_vectors() {
    let f = LocalFeatures::new(Array2::zeros((0, 2)), Array2::zeros((0, 2)), vec![], (10, 10)).expect("empty");
    let cb = two_words();
    for method in PoolingMethod::all_defaults() {
        if matches!(method, PoolingMethod::Rmac { .. }) {
            continue;
        }
        let v = method.pool(&PoolInput::new(&f).with_codebook(&cb)).expect("pool");
        assert_eq!(v.len(), method.output_dim(2, 2), "{method}");
        assert!(v.iter().all(|&x| x == 0.0), "{method}: {v:?}");
    }
}

/// Random features spread over a `w x h` image (descriptor dim `d`).
fn random_features(n: usize, d: usize, size: (u32, u32), seed: u64) -> LocalFeatures {
    use rand::Rng;
    let mut r = rng(seed);
    let mut desc = Array2::from_shape_simple_fn((n, d), || normal(&mut r));
    crate::local::l2_normalize_rows(&mut desc);
    let xy = Array2::from_shape_fn((n, 2), |(_, j)| {
        let ext = if j == 0 { size.0 } else { size.1 } as f32;
        r.random::<f32>() * ext
    });
    LocalFeatures::new(desc, xy, vec![1.0; n], size).expect("features")
}

fn random_codebook(k: usize, d: usize, seed: u64) -> Codebook {
    let mut r = rng(seed);
    let mut c = Array2::from_shape_simple_fn((k, d), || normal(&mut r));
    crate::local::l2_normalize_rows(&mut c);
    Codebook::new(c).expect("codebook")
}

/// SPVP with the single level 1 is exactly VLAD of the whole image.
#[test]
fn spvp_level_one_equals_vlad() {
    let f = random_features(200, 8, (640, 480), 1);
    let cb = random_codebook(16, 8, 2);
    let s = spvp(&f, &cb, &SpvpConfig::with_levels(&[1])).expect("spvp");
    let v = vlad(&f, &cb, VladNorm::default()).expect("vlad");
    assert_close(&s, &v, 1e-7, "spvp(1) vs vlad");
    // MOP with one level is VLAD too.
    let m = mop(&f, &cb, &MopConfig::with_levels(&[1])).expect("mop");
    assert_close(&m, &v, 1e-6, "mop(1) vs vlad");
}

/// SPVP block layout: level 1 then the 2x2 patches row-major; each block is
/// the VLAD of the features inside that patch (scaled by the final L2), and a
/// patch without features is a zero block.
#[test]
fn spvp_blocks_are_patch_vlads() {
    let cb = two_words();
    // 100 x 100 image. Patch (0,0): x1; patch (0,1): x2, x3; patch (1,1): x4;
    // patch (1,0) empty.
    let desc: [&[f32]; 4] = [&[1.0, 2.0], &[0.0, -1.0], &[3.0, 3.0], &[5.0, 1.0]];
    let xy = [(10.0, 10.0), (60.0, 20.0), (99.0, 0.0), (75.0, 75.0)];
    let f = features(&desc, &xy, (100, 100));
    let s = spvp(&f, &cb, &SpvpConfig::with_levels(&[1, 2])).expect("spvp");
    assert_eq!(s.len(), 5 * 4);
    assert!((norm(&s) - 1.0).abs() < 1e-6);
    let blocks: Vec<&[f32]> = s.chunks(4).collect();
    let scale = 1.0 / 4f32.sqrt(); // four non-empty unit blocks
    let whole = vlad(&f, &cb, VladNorm::default()).expect("vlad");
    let sub = |idx: &[usize]| {
        let d: Vec<&[f32]> = idx.iter().map(|&i| desc[i]).collect();
        let p: Vec<(f32, f32)> = idx.iter().map(|&i| xy[i]).collect();
        let v = vlad(&features(&d, &p, (100, 100)), &cb, VladNorm::default()).expect("vlad");
        v.iter().map(|x| x * scale).collect::<Vec<f32>>()
    };
    assert_close(blocks[0], &whole.iter().map(|x| x * scale).collect::<Vec<_>>(), 1e-6, "level 1");
    assert_close(blocks[1], &sub(&[0]), 1e-6, "patch (0,0)");
    assert_close(blocks[2], &sub(&[1, 2]), 1e-6, "patch (0,1)");
    assert_eq!(blocks[3], &[0.0; 4], "empty patch (1,0)");
    assert_close(blocks[4], &sub(&[3]), 1e-6, "patch (1,1)");
}

/// Moving the features of the top-left quadrant to the top-right one and
/// vice versa permutes the 2x2 patches (and, since the move is a translation
/// by half the image, the 4x4 patches): MOP, being orderless per level, does
/// not change; SPVP, being ordered, does.
#[test]
fn quadrant_swap_changes_spvp_not_mop() {
    let size = (640u32, 640u32);
    let cb = random_codebook(8, 6, 3);
    // Different content per quadrant: descriptors biased towards a different
    // word in each quadrant.
    let base = random_features(400, 6, size, 4);
    let mut desc = base.desc.clone();
    for (i, mut row) in desc.rows_mut().into_iter().enumerate() {
        let q = patch_index(base.xy[[i, 0]], base.xy[[i, 1]], size, 2);
        row += &(&cb.centroids.row(q) * 2.0);
    }
    crate::local::l2_normalize_rows(&mut desc);
    let original = LocalFeatures::new(desc.clone(), base.xy.clone(), base.score.clone(), size).expect("f");
    let mut swapped_xy = base.xy.clone();
    for mut p in swapped_xy.rows_mut() {
        if p[1] < 320.0 {
            p[0] = if p[0] < 320.0 { p[0] + 320.0 } else { p[0] - 320.0 };
        }
    }
    let swapped = LocalFeatures::new(desc, swapped_xy, base.score.clone(), size).expect("f");

    let mop_a = mop(&original, &cb, &MopConfig::default()).expect("mop");
    let mop_b = mop(&swapped, &cb, &MopConfig::default()).expect("mop");
    assert_close(&mop_a, &mop_b, 1e-6, "MOP after swap");
    let max_a = mop(&original, &cb, &MopConfig { aggregate: MopAggregate::Max, ..MopConfig::default() }).expect("mop");
    let max_b = mop(&swapped, &cb, &MopConfig { aggregate: MopAggregate::Max, ..MopConfig::default() }).expect("mop");
    assert_close(&max_a, &max_b, 1e-6, "max-MOP after swap");

    let spvp_a = spvp(&original, &cb, &SpvpConfig::default()).expect("spvp");
    let spvp_b = spvp(&swapped, &cb, &SpvpConfig::default()).expect("spvp");
    let diff: f32 = spvp_a.iter().zip(&spvp_b).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt();
    assert!(diff > 0.3, "SPVP barely changed: {diff}");
    // The whole-image block is the same in both (same features).
    let bd = 8 * 6;
    let scale_a = norm(&spvp_a[..bd]);
    let scale_b = norm(&spvp_b[..bd]);
    assert_close(&spvp_a[..bd], &spvp_b[..bd].iter().map(|x| x * scale_a / scale_b).collect::<Vec<_>>(), 1e-6, "level 1");
}

/// GeM with p = 1 is SpoC; with p = 50 it is within 5e-3 of MAC (after L2
/// normalisation the N^(-1/p) factor cancels), getting closer as p grows.
/// Also MAC and SpoC by hand.
#[test]
fn gem_interpolates_spoc_and_mac() {
    let f = features(&[&[1.0, 0.0], &[0.0, 2.0]], &[(0.0, 0.0), (1.0, 1.0)], (4, 4));
    let s5 = 5f32.sqrt();
    assert_close(&mac(&f).expect("mac"), &[1.0 / s5, 2.0 / s5], 1e-6, "mac");
    assert_close(&spoc(&f).expect("spoc"), &[1.0 / s5, 2.0 / s5], 1e-6, "spoc");

    let mut r = rng(9);
    let desc = Array2::from_shape_simple_fn((30, 7), || normal(&mut r).abs());
    let f = LocalFeatures::new(desc, Array2::zeros((30, 2)), vec![0.0; 30], (8, 8)).expect("f");
    assert_close(&gem(&f, 1.0, GemInput::NonNegative).expect("gem"), &spoc(&f).expect("spoc"), 1e-6, "gem(1)");
    // The gap to MAC shrinks as p grows: below 5e-3 at p = 50, 1e-3 at 200.
    let mac_v = mac(&f).expect("mac");
    let gap = |p: f32| {
        let g = gem(&f, p, GemInput::NonNegative).expect("gem");
        g.iter().zip(&mac_v).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max)
    };
    let (g5, g20, g50, g200) = (gap(5.0), gap(20.0), gap(50.0), gap(200.0));
    assert!(g5 > g20 && g20 > g50 && g50 > g200, "gaps {g5} {g20} {g50} {g200}");
    assert!(g50 < 5e-3 && g200 < 1e-3, "gaps {g50} {g200}");
    // Signed variant: p = 1 is still the mean on signed data.
    let signed = LocalFeatures { desc: f.desc.mapv(|v| v - 0.5), ..f.clone() };
    assert_close(&gem(&signed, 1.0, GemInput::Signed).expect("gem"), &spoc(&signed).expect("spoc"), 1e-6, "signed gem(1)");
    assert_eq!(GemInput::detect(&signed), GemInput::Signed);
    assert_eq!(GemInput::detect(&f), GemInput::NonNegative);
    assert!(gem(&f, 0.0, GemInput::NonNegative).is_err());
}

/// TF-IDF by hand: database word lists {0,1}, {0}, {0,2,2} give document
/// frequencies (3, 1, 1) of 3 images, so idf = (ln 1, ln 3, ln 3). An image
/// with words (0, 2, 2) has tf = (1/3, 0, 2/3) and weighted histogram
/// (0, 0, 2/3 ln 3) -> (0, 0, 1). Without IDF: (1, 0, 2)/√5.
#[test]
fn bow_tf_idf_by_hand() {
    let docs: [&[u32]; 3] = [&[0, 1], &[0], &[0, 2, 2]];
    let idf = Idf::fit(docs, 3).expect("idf");
    assert_close(&idf.weights, &[0.0, 3f32.ln(), 3f32.ln()], 1e-6, "idf");
    let cb = Codebook::new(array![[0.0], [10.0], [20.0]]).expect("cb");
    let f = features(&[&[0.1], &[19.0], &[21.0]], &[(0.0, 0.0); 3], (4, 4));
    assert_close(&bow(&f, &cb, Some(&idf)).expect("bow"), &[0.0, 0.0, 1.0], 1e-6, "tf-idf");
    let s5 = 5f32.sqrt();
    assert_close(&bow(&f, &cb, None).expect("bow"), &[1.0 / s5, 0.0, 2.0 / s5], 1e-6, "tf");
    assert!(Idf::fit([&[5u32][..]], 3).is_err());
}

/// Soft assignment: a very large alpha reproduces hard VLAD; a tiny alpha
/// spreads each feature uniformly, so V_k = (1/K) Σ_i (x_i - c_k).
#[test]
fn netvlad_soft_limits() {
    let f = features(&[&[1.0, 2.0], &[0.0, -1.0], &[3.0, 3.0]], &[(1.0, 1.0); 3], (10, 10));
    let cb = two_words();
    let hard = vlad(&f, &cb, VladNorm::none()).expect("vlad");
    let sharp = netvlad_soft(&f, &cb, 1e4, VladNorm::none()).expect("soft");
    assert_close(&sharp, &hard, 1e-5, "alpha -> inf");
    let flat = netvlad_soft(&f, &cb, 1e-9, VladNorm::none()).expect("soft");
    // Σ x = (4, 4): word 0: (4, 4)/2 = (2, 2); word 1: ((4, 4) - 3·(4, 0))/2 = (-4, 2).
    assert_close(&flat, &[2.0, 2.0, -4.0, 2.0], 1e-4, "alpha -> 0");
    let alpha = netvlad_alpha(f.desc.view(), &cb).expect("alpha");
    // Gaps d2 - d1: 13-5, 17-1, 18-10 -> mean 32/3.
    assert!((alpha - 100f32.ln() * 3.0 / 32.0).abs() < 1e-5);
}

/// R-MAC region layout and pooling.
#[test]
fn rmac_regions_and_pooling() {
    // Square 10x10 map, 3 levels: 1 + 4 + 9 regions of sides 10, 6, 5.
    let regions = rmac_regions(10, 10, 3);
    assert_eq!(regions.len(), 14);
    assert_eq!(regions[0], Region { x: 0, y: 0, size: 10 });
    assert!(regions[1..5].iter().all(|r| r.size == 6));
    assert_eq!(regions[4], Region { x: 4, y: 4, size: 6 });
    assert!(regions[5..].iter().all(|r| r.size == 5));
    // Rectangular map: every region inside the grid, more along the long side.
    let wide = rmac_regions(30, 20, 3);
    assert!(wide.iter().all(|r| r.x + r.size <= 30 && r.y + r.size <= 20));
    assert!(wide.iter().filter(|r| r.y == 0 && r.size == 20).count() >= 2);

    let mut r = rng(6);
    let map = Array3::from_shape_simple_fn((5, 7, 9), || normal(&mut r).max(0.0));
    // One level on a square map is a single full region: R-MAC = MAC.
    let sq = Array3::from_shape_simple_fn((5, 6, 6), || normal(&mut r).max(0.0));
    let dense = LocalFeatures::from_map(sq.view(), 1.0, false).expect("dense");
    assert_close(&rmac(sq.view(), 1).expect("rmac"), &mac(&dense).expect("mac"), 1e-6, "rmac(l=1)");
    // The feature-set version on all locations equals the dense version.
    let all = LocalFeatures::from_map(map.view(), 16.0, false).expect("all");
    assert_close(&rmac_features(&all, 16.0, 3).expect("rmac f"), &rmac(map.view(), 3).expect("rmac"), 1e-6, "rmac_features");
    assert!(rmac(map.view(), 0).is_err());
}

/// Parsing: bare names get defaults, parameters in both spellings,
/// `Display` round-trips, junk is rejected.
#[test]
fn pooling_method_parse_and_display() {
    let cases = [
        ("mac", PoolingMethod::Mac),
        ("SPoC", PoolingMethod::Spoc),
        ("gem", PoolingMethod::Gem { p: 3.0 }),
        ("gem(p=2.5)", PoolingMethod::Gem { p: 2.5 }),
        ("gem(4)", PoolingMethod::Gem { p: 4.0 }),
        ("rmac", PoolingMethod::Rmac { levels: 3 }),
        ("rmac(l=2)", PoolingMethod::Rmac { levels: 2 }),
        ("bow", PoolingMethod::Bow),
        ("vlad", PoolingMethod::vlad()),
        ("netvlad-soft", PoolingMethod::NetVladSoft { alpha: 100.0 }),
        ("netvlad_soft(alpha=20)", PoolingMethod::NetVladSoft { alpha: 20.0 }),
        ("mop", PoolingMethod::Mop { levels: vec![1, 2, 4] }),
        ("mop(1, 2)", PoolingMethod::Mop { levels: vec![1, 2] }),
        ("spvp", PoolingMethod::spvp(&[1, 2, 4])),
        ("spvp(1,2,4)", PoolingMethod::spvp(&[1, 2, 4])),
        ("spvp(1,3)", PoolingMethod::spvp(&[1, 3])),
    ];
    for (s, want) in cases {
        let got: PoolingMethod = s.parse().unwrap_or_else(|e| panic!("{s}: {e}"));
        assert_eq!(got, want, "{s}");
        let shown = got.to_string();
        assert_eq!(shown.parse::<PoolingMethod>().expect("round trip"), got, "{shown}");
    }
    assert_eq!(PoolingMethod::Gem { p: 3.0 }.to_string(), "gem(p=3)");
    assert_eq!(PoolingMethod::spvp(&[1, 2, 4]).to_string(), "spvp(1,2,4)");
    assert_eq!(PoolingMethod::NetVladSoft { alpha: 100.0 }.to_string(), "netvlad-soft(alpha=100)");
    for bad in ["", "foo", "mac(1)", "gem(p=-1)", "gem(q=2)", "spvp(0)", "spvp(1,2", "gem(1,2)", "rmac(l=0)"] {
        assert!(bad.parse::<PoolingMethod>().is_err(), "{bad:?} should not parse");
    }
}

/// The documented dimension table (K = 256, D = 40).
#[test]
fn output_dimensions() {
    let dim = |s: &str| s.parse::<PoolingMethod>().expect("parse").output_dim(40, 256);
    assert_eq!(dim("gem"), 40);
    assert_eq!(dim("bow"), 256);
    assert_eq!(dim("vlad"), 10_240);
    assert_eq!(dim("spvp(1)"), 10_240);
    assert_eq!(dim("spvp(1,2)"), 51_200);
    assert_eq!(dim("spvp(1,2,4)"), 215_040);
    assert_eq!(dim("mop(1,2,4)"), 30_720);
    let layout = PyramidLayout::new(&[1, 2, 4], 256, 40).expect("layout");
    assert_eq!(layout.dim(), 215_040);
    assert_eq!(layout.patch_position(5), Some((2, 0, 0)));
    assert_eq!(layout.patch_position(20), Some((2, 3, 3)));
    assert_eq!(layout.patch_position(21), None);
}

/// Dispatch through `PoolingMethod::pool` matches the direct functions and
/// reports missing inputs.
#[test]
fn pool_dispatch() {
    let f = random_features(50, 4, (64, 64), 12);
    let cb = random_codebook(5, 4, 13);
    let input = PoolInput::new(&f).with_codebook(&cb);
    let spvp_direct = spvp(&f, &cb, &SpvpConfig::default()).expect("spvp");
    assert_eq!("spvp".parse::<PoolingMethod>().expect("p").pool(&input).expect("pool"), spvp_direct);
    let err = PoolingMethod::vlad().pool(&PoolInput::new(&f)).expect_err("needs codebook");
    assert!(err.to_string().contains("codebook"), "{err}");
    assert!(PoolingMethod::Rmac { levels: 3 }.pool(&input).is_err(), "needs dense map");
    for m in PoolingMethod::all_defaults() {
        if let Ok(v) = m.pool(&input) {
            assert_eq!(v.len(), m.output_dim(4, 5), "{m}");
            assert!((norm(&v) - 1.0).abs() < 1e-5, "{m} not unit norm");
        }
    }
    let wrong = random_codebook(5, 3, 1);
    assert!(vlad(&f, &wrong, VladNorm::default()).is_err(), "dimension mismatch");
}

/// Patch-wise PCA of SPVP vectors: output length n_patches · d_out, unit
/// norm, empty patches stay zero blocks; shared and per-patch variants.
#[test]
fn spvp_pca_reduces_each_patch() {
    let cb = random_codebook(4, 3, 21);
    let layout = PyramidLayout::new(&[1, 2], 4, 3).expect("layout");
    let vectors: Vec<Vec<f32>> = (0..30)
        .map(|i| spvp(&random_features(40, 3, (100, 100), 100 + i), &cb, &SpvpConfig::with_levels(&[1, 2])).expect("spvp"))
        .collect();
    let mat = Array2::from_shape_fn((vectors.len(), layout.dim()), |(i, j)| vectors[i][j]);
    let cfg = PcaConfig::new(3, true, 0);
    for reducer in [
        SpvpPca::fit_shared(mat.view(), &layout, &cfg).expect("shared"),
        SpvpPca::fit_per_patch(mat.view(), &layout, &cfg).expect("per patch"),
    ] {
        assert_eq!(reducer.output_dim(), 15);
        let y = reducer.apply(&vectors[0]).expect("apply");
        assert_eq!(y.len(), 15);
        assert!((norm(&y) - 1.0).abs() < 1e-5);
        // A vector whose bottom-left patch is empty keeps a zero block there.
        let f = features(&[&[1.0, 0.0, 0.0], &[0.0, 1.0, 0.0]], &[(10.0, 10.0), (90.0, 90.0)], (100, 100));
        let v = spvp(&f, &cb, &SpvpConfig::with_levels(&[1, 2])).expect("spvp");
        let y = reducer.apply(&v).expect("apply");
        assert_eq!(&y[6..9], &[0.0; 3], "empty patch (0,1)");
        assert_eq!(&y[9..12], &[0.0; 3], "empty patch (1,0)");
        assert!(reducer.apply(&v[1..]).is_err());
    }
}

/// Patch membership at the edges: cell centres past the border clamp into
/// the last patch.
#[test]
fn patch_index_edges() {
    assert_eq!(patch_index(0.0, 0.0, (640, 480), 4), 0);
    assert_eq!(patch_index(639.9, 479.9, (640, 480), 4), 15);
    assert_eq!(patch_index(648.0, 488.0, (640, 480), 4), 15);
    assert_eq!(patch_index(320.0, 0.0, (640, 480), 2), 1);
    assert_eq!(patch_index(319.9, 240.0, (640, 480), 2), 2);
}

/// The VLAD-family variants, by hand on the two-word codebook: residual normalisation sums
/// unit residuals, a smaller power exponent flattens, equal level weights give every level the
/// same energy; option strings round-trip.
#[test]
fn vlad_variants_by_hand_and_by_name() {
    let cb = two_words();
    // Word 0 gets residuals (1, 2) and (0, -1); word 1 gets (-1, 3).
    let f = features(&[&[1.0, 2.0], &[0.0, -1.0], &[3.0, 3.0]], &[(1.0, 1.0), (2.0, 2.0), (3.0, 3.0)], (10, 10));
    let raw_rn = vlad(&f, &cb, VladNorm { residual: true, ..VladNorm::none() }).expect("rn");
    let s5 = 5f32.sqrt();
    let t10 = 10f32.sqrt();
    assert_close(&raw_rn, &[1.0 / s5, 2.0 / s5 - 1.0, -1.0 / t10, 3.0 / t10], 1e-6, "unit residuals summed");
    let p3 = vlad(&f, &cb, VladNorm { alpha: 0.3, intra: false, l2: false, ..VladNorm::default() }).expect("pow");
    assert_close(&p3, &[1.0, 1.0, -1.0, 3f32.powf(0.3)], 1e-6, "sign(v)|v|^0.3 of (1, 1, -1, 3)");

    // Levels [1, 2] with every feature in one patch: 2 non-empty unit blocks. Patch weights give
    // both 1/√2; equal weights scale the 2x2 level by 1/2 before the final L2.
    let one = features(&[&[1.0, 2.0]], &[(1.0, 1.0)], (10, 10));
    let eq = SpvpConfig { weights: LevelWeights::Equal, ..SpvpConfig::with_levels(&[1, 2]) };
    let e = spvp(&one, &cb, &eq).expect("spvp");
    let (l1, l2): (f32, f32) = (norm(&e[..4]), norm(&e[4..]));
    assert!((l1 / l2 - 2.0).abs() < 1e-5, "level 1 : level 2 = 1 : 1/2, got {l1} : {l2}");

    for s in ["vlad(pow=0.3,rn)", "vlad(nointra)", "spvp(1,2,lw=equal,rn)", "spvp(1,2,4,lw=1:0.5:0.25,pow=0.2)", "spvp(1,2)"] {
        let m: PoolingMethod = s.parse().unwrap_or_else(|e| panic!("{s}: {e}"));
        assert_eq!(m.to_string(), s, "canonical");
    }
    assert_eq!("vlad".parse::<PoolingMethod>().unwrap(), PoolingMethod::vlad());
    assert!("vlad(pow=2)".parse::<PoolingMethod>().is_err());
    assert!("vlad(fast)".parse::<PoolingMethod>().is_err());
    assert!("spvp(1,2,lw=1:2:3)".parse::<PoolingMethod>().is_err(), "3 weights for 2 levels");
    let p: crate::pipeline::PipelineSpec = "spvp(1,2,lw=equal,rn;k=64)".parse().unwrap();
    assert_eq!(p.to_string(), "effnet-lite0/s16/top1000/pca64 | spvp(1,2,lw=equal,rn;k=64) | pca-w(2048;p=0.5)");
    assert_eq!(p.to_string().parse::<crate::pipeline::PipelineSpec>().unwrap(), p);
}

/// Soft spatial assignment: weights sum to one, a feature at a patch centre votes for that patch
/// alone, one on the border between two patches splits evenly, and the grammar round-trips.
#[test]
fn soft_patch_assignment() {
    use crate::methods::pyramid::soft_patches;
    for &(x, y) in &[(0.0f32, 0.0f32), (100.0, 37.0), (319.0, 239.0), (160.0, 120.0), (639.0, 479.0)] {
        for g in [1usize, 2, 4] {
            let w = soft_patches(x, y, (640, 480), g);
            let total: f64 = w.iter().map(|p| p.1).sum();
            assert!((total - 1.0).abs() < 1e-9, "({x}, {y}) g={g}: {w:?}");
            assert!(w.iter().all(|&(p, _)| p < g * g));
        }
    }
    // Centre of the top-left patch of a 2x2 grid over 640x480.
    assert_eq!(soft_patches(160.0, 120.0, (640, 480), 2), vec![(0, 1.0)]);
    // On the vertical border between the two top patches (x = 320), at their centre height.
    let border = soft_patches(320.0, 120.0, (640, 480), 2);
    assert_eq!(border.len(), 2);
    assert!(border.iter().all(|&(p, w)| (p == 0 || p == 1) && (w - 0.5).abs() < 1e-9), "{border:?}");
    let m: PoolingMethod = "spvp(1,2,soft,lw=equal)".parse().unwrap();
    assert_eq!(m.to_string(), "spvp(1,2,soft,lw=equal)");
    assert_eq!(m.to_string().parse::<PoolingMethod>().unwrap(), m);
}
