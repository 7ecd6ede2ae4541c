//! The Rust port against PyTorch's own numbers (`shared/data/reference-outputs`), on real weights.
//! Needs `vpr models fetch` to have run (the test command in the README does it).

use ndarray::{ArrayD, Axis};
use std::path::{Path, PathBuf};
use vpr_backbone::{image_tensor, store, Backbone, Head, BackboneKind, SessionOptions};

fn shared(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data").join(rel)
}

fn reference(name: &str) -> ArrayD<f32> {
    vpr_data::npy::read_array::<f32>(&shared(&format!("reference-outputs/{name}.npy"))).unwrap()
}

fn input(rel: &str) -> ndarray::Array4<f32> {
    let img = vpr_data::load_rgb(&shared(rel), Default::default()).unwrap();
    image_tensor(&img)
}

fn max_abs_diff(a: &ArrayD<f32>, b: &ArrayD<f32>) -> f32 {
    assert_eq!(a.shape(), b.shape(), "shapes differ");
    a.iter().zip(b.iter()).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn load(kind: BackboneKind, head: Head) -> Backbone {
    Backbone::load(&store::default_home(), kind, head, SessionOptions::default())
        .unwrap_or_else(|e| panic!("{e:#}\n(the models must be fetched first: `cargo run --release -- models fetch`)"))
}

fn check_effnet(kind: BackboneKind, tag: &str) {
    let mut net = load(kind, Head::All);
    for img in ["coffee", "chelsea"] {
        let out = net.run(input(&format!("reference-outputs/{img}_224.png")).view()).unwrap();
        let logits = out[3].index_axis(Axis(0), 0).to_owned().into_dyn();
        let d = max_abs_diff(&logits, &reference(&format!("{tag}_{img}224_logits")));
        println!("{tag} {img} logits: max abs diff {d:.2e}");
        assert!(d <= 1e-3, "{tag} {img} logits differ by {d}");
    }
    let out = net.run(input("tokyo-pair/database/tokyo_db.png").view()).unwrap();
    for (i, s) in ["s8", "s16", "s32"].iter().enumerate() {
        let got = out[i].index_axis(Axis(0), 0).to_owned().into_dyn();
        let d = max_abs_diff(&got, &reference(&format!("{tag}_tokyo640x480_{s}")));
        println!("{tag} tokyo {s} {:?}: max abs diff {d:.2e}", got.shape());
        assert!(d <= 1e-3, "{tag} {s} differs by {d}");
    }
}

#[test]
fn effnet_lite0_matches_pytorch() {
    check_effnet(BackboneKind::EffnetLite0, "lite0");
}

#[test]
fn effnet_lite2_matches_pytorch() {
    check_effnet(BackboneKind::EffnetLite2, "lite2");
}

#[test]
fn xfeat_matches_pytorch() {
    let mut net = load(BackboneKind::Xfeat, Head::All);
    let out = net.run(input("tokyo-pair/database/tokyo_db.png").view()).unwrap();
    for (i, name) in ["feats_raw", "keypoint_logits", "reliability"].iter().enumerate() {
        let got = out[i].index_axis(Axis(0), 0).to_owned().into_dyn();
        let d = max_abs_diff(&got, &reference(&format!("xfeat_tokyo640x480_{name}")));
        println!("xfeat {name} {:?}: max abs diff {d:.2e}", got.shape());
        assert!(d <= 1e-3, "xfeat {name} differs by {d}");
    }
}

#[test]
fn xfeat_top1024_keypoints_match_pytorch() {
    use vpr_backbone::keypoints::{detect_and_compute, KeypointConfig};
    let mut net = load(BackboneKind::Xfeat, Head::All);
    let out = net.run(input("tokyo-pair/database/tokyo_db.png").view()).unwrap();
    let maps: Vec<_> = out.iter().map(|o| o.index_axis(Axis(0), 0).into_dimensionality::<ndarray::Ix3>().unwrap()).collect();
    let kp = detect_and_compute(maps[0], maps[1], maps[2], KeypointConfig { top_k: 1024, ..Default::default() });
    let want = reference("xfeat_tokyo640x480_top1024_keypoints_xy");
    let want_scores = reference("xfeat_tokyo640x480_top1024_scores");
    assert_eq!(kp.xy.nrows(), want.shape()[0]);
    let ours: std::collections::HashSet<(i64, i64)> =
        kp.xy.rows().into_iter().map(|r| (r[0].round() as i64, r[1].round() as i64)).collect();
    let theirs: Vec<(i64, i64)> = (0..want.shape()[0])
        .map(|i| (want[[i, 0]].round() as i64, want[[i, 1]].round() as i64))
        .collect();
    let agree = theirs.iter().filter(|p| ours.contains(p)).count() as f64 / theirs.len() as f64;
    let score_diff = kp.scores.iter().zip(want_scores.iter()).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    println!("xfeat top-1024 keypoints: {:.1}% agree with PyTorch; max score diff in rank order {score_diff:.2e}", agree * 100.0);
    assert!(agree >= 0.95, "only {:.1}% of keypoints agree", agree * 100.0);
    // Descriptors are unit vectors.
    for r in kp.descriptors.rows() {
        assert!((r.dot(&r) - 1.0).abs() < 1e-4);
    }
}

/// The Rust PyTorch reader on the original files (legacy pickle for the EfficientNets, zip for
/// XFeat): verified hashes, and exactly the tensors of the converted weights.
#[test]
fn torch_reader_reads_the_original_weight_files() {
    let home = store::default_home();
    for src in &store::SOURCES {
        let path = store::source_path(&home, src);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e} (run `vpr models fetch`)", path.display()));
        assert_eq!(store::sha256_hex(&bytes), src.sha256, "{}", path.display());
        let sd = vpr_backbone::torch::read_file(&path).unwrap();
        let converted = store::read_weights(&home, src.name).unwrap().state;
        assert!(sd == converted, "{}: conversion differs from the stored weights", src.name);
        let n: usize = sd.values().map(|t| t.numel()).sum();
        println!("{}: {} tensors, {n} values", src.name, sd.len());
        assert!(n > 1_000_000 || src.name == "xfeat" && n > 500_000);
    }
    // Truncated files are errors, not panics.
    let src = &store::SOURCES[0];
    let bytes = std::fs::read(store::source_path(&home, src)).unwrap();
    let d = tempfile::tempdir().unwrap();
    let cut = d.path().join("cut.pth");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = vpr_backbone::torch::read_file(&cut).unwrap_err();
    assert!(format!("{e:#}").contains("cut.pth"), "{e:#}");
}
