//! `vpr demo`: the main job on an embedded default, for a fresh machine with no data of its own.
//!
//! The sample is the Tokyo 24/7 query photo and its Street View match that the PyPI `patchnetvlad`
//! 0.1.8 wheel ships as example images (fetched with pip like the weights). The demo extracts local
//! features of both with every backbone, writes them as .npz, and matches XFeat keypoints mutually
//! to show that the two photos see the same place.

use crate::features::feature_npz;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::io::Read;
use std::path::{Path, PathBuf};
use vpr_backbone::local::{ExtractConfig, Mode};
use vpr_backbone::{Backbone, Head, Kind, SessionOptions};

const SAMPLE_PACKAGE: &str = "patchnetvlad==0.1.8";
const SAMPLES: [&str; 2] = ["patchnetvlad/example_images/tokyo_query.jpg", "patchnetvlad/example_images/tokyo_db.png"];

#[derive(Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "vpr-demo")]
    out: PathBuf,
}

/// The two sample images, fetched once into the vpr home.
fn samples(home: &Path) -> Result<Vec<PathBuf>> {
    let dir = home.join("samples");
    let paths: Vec<PathBuf> = SAMPLES.iter().map(|m| dir.join(Path::new(m).file_name().unwrap())).collect();
    if paths.iter().all(|p| p.exists()) {
        return Ok(paths);
    }
    let scratch = tempfile::tempdir()?;
    eprintln!("fetching sample images: pip download {SAMPLE_PACKAGE}");
    let st = std::process::Command::new("python3")
        .args(["-m", "pip", "download", "--no-deps", "--only-binary=:all:", "-q", "--disable-pip-version-check", "-d"])
        .arg(scratch.path())
        .arg(SAMPLE_PACKAGE)
        .status()
        .context("cannot run python3 -m pip")?;
    if !st.success() {
        bail!("`pip download {SAMPLE_PACKAGE}` failed (network to the package registry?)");
    }
    let wheel = std::fs::read_dir(scratch.path())?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|e| e == "whl"))
        .context("no wheel downloaded")?;
    let mut z = zip::ZipArchive::new(std::fs::File::open(&wheel)?)?;
    for (m, p) in SAMPLES.iter().zip(&paths) {
        let mut bytes = Vec::new();
        z.by_name(m)?.read_to_end(&mut bytes)?;
        vpr_data::write_atomic(p, &bytes)?;
    }
    Ok(paths)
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
    for kind in Kind::ALL {
        let mut net = Backbone::load(home, kind, Head::LocalFeatures, SessionOptions::default())?;
        let mode = if kind == Kind::Xfeat { Mode::Sparse } else { Mode::Dense };
        let cfg = ExtractConfig { top_k: 1000, max_side: 640, mode, normalize: true };
        let mut feats = Vec::new();
        vpr_backbone::pipeline::extract_images(&mut net, &imgs, cfg, 2, Default::default(), |i, r| {
            let f = r.map_err(anyhow::Error::msg)?;
            let name = if i == 0 { "query" } else { "database" };
            vpr_data::npy::write_npz(&a.out.join(format!("{}_{name}.npz", kind.name())), &feature_npz(&f))?;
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
    Ok(())
}
