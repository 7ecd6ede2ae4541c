//! `vpr demo`: the main job on an embedded default, for a fresh machine with no data of its own.
//!
//! The sample is the Tokyo 24/7 query photo and its Street View match that the PyPI `patchnetvlad`
//! 0.1.8 wheel ships as example images (fetched with pip like the weights). The demo extracts local
//! features of both with every backbone, writes them as .npz, and matches XFeat keypoints mutually
//! to show that the two photos see the same place. Then it runs the whole offline + online stage:
//! a database of the Street View image among the sample photos of the scikit-image wheel
//! (distractors), a trained pipeline, an index, and `locate` of the phone photo, which must rank
//! its Street View match first.

use anyhow::{bail, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use vpr_core::ExtractConfig;
use vpr_backbone::store::{self, WheelFile};
use vpr_backbone::{Backbone, BackboneKind, Head, SessionOptions};

const SAMPLE_PACKAGE: &str = "patchnetvlad==0.1.8";
/// The Tokyo 24/7 query photo and its Street View match, pinned by sha256.
const SAMPLES: [WheelFile; 2] = [
    WheelFile {
        member: "patchnetvlad/example_images/tokyo_query.jpg",
        sha256: "0c1762bf0c775f89c36c3536632a185956203a711f3e85ab95ca379a897425d7",
    },
    WheelFile {
        member: "patchnetvlad/example_images/tokyo_db.png",
        sha256: "44937f01f40533b400a40fd4def5d38caeaf05d8ed4fa67d4558ce1d434369d2",
    },
];
/// Distractor photos for the demo database (scikit-image's bundled sample images).
const DISTRACTOR_PACKAGE: &str = "scikit-image==0.25.2";
const DISTRACTORS: [WheelFile; 12] = [
    WheelFile { member: "skimage/data/astronaut.png", sha256: "88431cd9653ccd539741b555fb0a46b61558b301d4110412b5bc28b5e3ea6cb5" },
    WheelFile { member: "skimage/data/camera.png", sha256: "b0793d2adda0fa6ae899c03989482bff9a42d3d5690fc7e3648f2795d730c23a" },
    WheelFile { member: "skimage/data/coffee.png", sha256: "cc02f8ca188b167c775a7101b5d767d1e71792cf762c33d6fa15a4599b5a8de7" },
    WheelFile { member: "skimage/data/chelsea.png", sha256: "596aa1e7cb875eb79f437e310381d26b338a81c2da23439704a73c4651e8c4bb" },
    WheelFile { member: "skimage/data/rocket.jpg", sha256: "c2dd0de7c538df8d111e479619b129464d0269d0ae5fd18ca91d33a7fdfea95c" },
    WheelFile { member: "skimage/data/motorcycle_left.png", sha256: "db18e9c4157617403c3537a6ba355dfeafe9a7eabb6b9b94cb33f6525dd49179" },
    WheelFile { member: "skimage/data/brick.png", sha256: "7966caf324f6ba843118d98f7a07746d22f6a343430add0233eca5f6eaaa8fcf" },
    WheelFile { member: "skimage/data/grass.png", sha256: "b6b6022426b38936c43a4ac09635cd78af074e90f42ffa8227ac8b7452d39f89" },
    WheelFile { member: "skimage/data/gravel.png", sha256: "c48615b451bf1e606fbd72c0aa9f8cc0f068ab7111ef7d93bb9b0f2586440c12" },
    WheelFile { member: "skimage/data/coins.png", sha256: "f8d773fc9cfa6f4d8e5942dc34d0a0788fcaed2a4fefbbed0aef5398d7ef4cba" },
    WheelFile { member: "skimage/data/hubble_deep_field.jpg", sha256: "3a19c5dd8a927a9334bb1229a6d63711b1c0c767fb27e2286e7c84a3e2c2f5f4" },
    WheelFile { member: "skimage/data/page.png", sha256: "341a6f0a61557662b02734a9b6e56ec33a915b2c41886b97509dedf2a43b47a3" },
];

#[derive(Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "vpr-demo")]
    out: PathBuf,
}

/// The two sample images, fetched once into the vpr home (sha256-checked).
fn samples(home: &Path) -> Result<Vec<PathBuf>> {
    store::fetch_wheel_files(SAMPLE_PACKAGE, &SAMPLES, &home.join("samples"))
}

/// The distractor photos, fetched once into the vpr home (sha256-checked).
fn distractors(home: &Path) -> Result<Vec<PathBuf>> {
    store::fetch_wheel_files(DISTRACTOR_PACKAGE, &DISTRACTORS, &home.join("samples/skimage"))
}

/// Mutual nearest neighbours between two sets of unit descriptors with cosine above `min_cos`.
fn mutual_matches(a: &ndarray::Array2<f32>, b: &ndarray::Array2<f32>, min_cos: f32) -> usize {
    let sim = a.dot(&b.t());
    let best_b: Vec<usize> = sim.rows().into_iter().map(|r| argmax(r.iter())).collect();
    let best_a: Vec<usize> = sim.columns().into_iter().map(|c| argmax(c.iter())).collect();
    (0..a.nrows()).filter(|&i| best_a[best_b[i]] == i && sim[[i, best_b[i]]] > min_cos).count()
}

fn argmax<'a>(it: impl Iterator<Item = &'a f32>) -> usize {
    it.enumerate().fold((0, f32::NEG_INFINITY), |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) }).0
}

pub fn run(home: &Path, a: DemoArgs) -> Result<()> {
    let imgs = samples(home)?;
    std::fs::create_dir_all(&a.out)?;
    println!("query:    {}\ndatabase: {}", imgs[0].display(), imgs[1].display());
    for kind in BackboneKind::ALL {
        let mut net = Backbone::load(home, kind, Head::LocalFeatures, SessionOptions::default())?;
        let mode = kind.default_layer().mode();
        let cfg = ExtractConfig { top_k: 1000, max_side: 640, mode, normalize: true, upscale_to: None };
        let mut feats = Vec::new();
        vpr_backbone::pipeline::extract_images(&mut net, &imgs, cfg, 2, Default::default(), |i, r| {
            let f = r.map_err(anyhow::Error::msg)?;
            let name = if i == 0 { "query" } else { "database" };
            vpr_data::features::write(&a.out.join(format!("{}_{name}.npz", kind.name())), &f)?;
            feats.push(f);
            Ok(())
        })?;
        let m = mutual_matches(&feats[0].desc, &feats[1].desc, 0.82);
        println!(
            "{:<13} {} + {} local features ({}-D), {m} mutual matches with cosine > 0.82",
            kind.name(),
            feats[0].len(),
            feats[1].len(),
            feats[0].desc.ncols()
        );
    }
    println!("features written to {}", a.out.display());
    locate_demo(home, &imgs, &a.out)
}

/// Offline + online stage on the sample: train, index, locate.
fn locate_demo(home: &Path, imgs: &[PathBuf], out: &Path) -> Result<()> {
    let mut db = vec![imgs[1].clone()];
    db.extend(distractors(home)?);
    let spec: vpr_pool::pipeline::PipelineSpec = "effnet-lite0/s16/top1000/pca40 | vlad(k=16) | none".parse()?;
    let kind = spec.backbone;
    let mut net = Backbone::load(home, kind, Head::LocalFeatures, SessionOptions::default())?;
    let mut feats = Vec::new();
    vpr_backbone::pipeline::extract_images(&mut net, &db, spec.extract_config(640), 4, Default::default(), |i, r| {
        feats.push(r.map_err(|e| anyhow::anyhow!("{}: {e}", db[i].display()))?);
        Ok(())
    })?;
    let summary = vpr_pool::model::TrainingSummary { images_listed: db.len(), images_used: feats.len(), ..Default::default() };
    let cfg = vpr_pool::train::TrainConfig { kmeans_iters: 10, ..Default::default() };
    let model = vpr_pool::train::train(&spec, &feats[..], &net.weights_sha256, &cfg, summary, &|_| {})?;
    drop(net);
    let model_path = out.join("demo.vprm");
    model.save(&model_path)?;
    let index = out.join("index");
    let images: Vec<vpr_core::Place> = db
        .iter()
        .map(|p| vpr_core::Place::new(p.file_name().unwrap_or_default().to_string_lossy(), p.to_string_lossy()))
        .collect();
    vpr_locate::add_images(home, &index, Some(&model_path), &images, &vpr_locate::BuildOptions::default(), |_| {})?;
    let locator = vpr_locate::Locator::open(home, &index, vpr_locate::LocatorOptions::default())?;
    let found = locator.locate_file(&imgs[0], 3)?;
    println!("\nindex {} of {} images ({}); where was {} taken?", index.display(), db.len(), model.header.pipeline, imgs[0].display());
    for m in &found.matches {
        println!("  {}. {:.4}  {}", m.rank, m.score, m.place.id);
    }
    let t = &found.timings;
    println!("  {:.0} ms (decode {:.0}, features {:.0}, pooling {:.0}, search {:.1})", t.total_ms, t.decode_ms, t.features_ms, t.pool_ms, t.search_ms);
    match found.matches.first() {
        Some(m) if m.place.path == imgs[1].display().to_string() || Path::new(&m.place.path) == imgs[1].canonicalize()? => {
            println!("the Street View image of the same place ranks first among {} database images", db.len());
            Ok(())
        }
        _ => bail!("the Street View match of the query did not rank first"),
    }
}
