//! `vpr bench backbone`: vpr's whole per-image path (decode, resize, normalise, infer, select
//! features, write .npz) beside ONNX Runtime alone on the same emitted graph — in-process through a
//! bare session, and through the Python `onnxruntime` package when it is installed — as ratios.

use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use std::time::Instant;
use vpr_backbone::runtime::Net;
use vpr_backbone::{image_tensor, Backbone, BackboneKind, Head, SessionOptions};
use vpr_core::ExtractConfig;

#[derive(Args)]
pub struct BackboneArgs {
    /// A 640x480 photo to use (default: the Tokyo 24/7 database image of ../shared/data when present,
    /// else a generated 640x480 JPEG).
    #[arg(long)]
    image: Option<PathBuf>,
    /// Backbones, comma-separated.
    #[arg(long, default_value = "effnet-lite0,effnet-lite2,xfeat", value_delimiter = ',')]
    backbone: Vec<String>,
    /// Batch sizes, comma-separated.
    #[arg(long, default_value = "1,8", value_delimiter = ',')]
    batch: Vec<usize>,
    /// Timed repetitions per measurement (the median is reported).
    #[arg(long, default_value_t = 10)]
    iters: usize,
    /// Inference threads (default: one per core).
    #[arg(long)]
    threads: Option<usize>,
}


/// Median seconds of `f` over `iters` runs after one warm-up.
fn time(iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64());
    }
    Ok(vpr_core::stats::median(&t).unwrap_or(f64::NAN))
}

fn bench_image(a: &BackboneArgs, scratch: &Path) -> Result<PathBuf> {
    if let Some(p) = &a.image {
        return Ok(p.clone());
    }
    if let Some(shared) = crate::shared_data("tokyo-pair/database/tokyo_db.png") {
        return Ok(shared);
    }
    // A structured (not flat) synthetic photo so the decoder does real work.
    let img = image::RgbImage::from_fn(640, 480, |x, y| {
        let v = ((x * 7 + y * 13) ^ (x * y / 5)) as u8;
        image::Rgb([v, v.wrapping_mul(3), (x / 3) as u8])
    });
    let p = scratch.join("bench.jpg");
    img.save(&p).context("writing the generated bench image")?;
    Ok(p)
}

const PY_BENCH: &str = r#"
import sys, time, numpy as np, onnxruntime as ort
path, threads, batch, iters, h, w = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
o = ort.SessionOptions(); o.intra_op_num_threads = threads; o.inter_op_num_threads = 1
o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
s = ort.InferenceSession(path, o, providers=["CPUExecutionProvider"])
x = (np.random.default_rng(0).random((batch, 3, h, w), dtype=np.float32) * 255).astype(np.float32)
name = s.get_inputs()[0].name
s.run(None, {name: x})
t = []
for _ in range(iters):
    a = time.perf_counter(); s.run(None, {name: x}); t.append(time.perf_counter() - a)
print(float(np.median(t)))
"#;

fn python_ort(onnx: &Path, threads: usize, batch: usize, iters: usize, h: usize, w: usize) -> Option<f64> {
    let out = std::process::Command::new("python3")
        .args(["-c", PY_BENCH])
        .arg(onnx)
        .args([threads, batch, iters, h, w].map(|v| v.to_string()))
        .output()
        .ok()?;
    if !out.status.success() {
        return None;
    }
    String::from_utf8_lossy(&out.stdout).trim().parse().ok()
}

pub fn backbone(home: &Path, a: BackboneArgs) -> Result<()> {
    let scratch = tempfile::tempdir()?;
    let image_path = bench_image(&a, scratch.path())?;
    let img = vpr_data::load_rgb(&image_path, Default::default())?;
    if img.dimensions() != (640, 480) {
        bail!("{}: the benchmark image must be 640x480, it is {:?}", image_path.display(), img.dimensions());
    }
    let mut opts = SessionOptions::default();
    if let Some(t) = a.threads {
        opts.threads = t;
    }
    let have_python = std::process::Command::new("python3")
            .args(["-c", "import onnxruntime, numpy"])
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
    println!("image {} (640x480), {} inference threads, median of {} runs", image_path.display(), opts.threads, a.iters);
    println!(
        "{:<13} {:>5} | {:>9} {:>8} | {:>10} {:>9} {:>9} | {:>11} {:>7}",
        "backbone", "batch", "vpr ms/im", "img/s", "bare ms/im", "decode ms", "vpr/bare+", "python ms/im", "ratio"
    );
    let decode = time(a.iters, || {
        let i = vpr_data::load_rgb(&image_path, Default::default())?;
        std::hint::black_box(image_tensor(&i));
        Ok(())
    })?;
    for name in &a.backbone {
        let kind: BackboneKind = name.parse().map_err(anyhow::Error::msg)?;
        let onnx = Backbone::graph(home, kind, Head::LocalFeatures)?;
        let onnx_path = scratch.path().join(format!("{}.onnx", kind.name()));
        std::fs::write(&onnx_path, &onnx)?;
        let mut bare = Net::from_onnx(home, &onnx, opts)?;
        let mut net = Backbone::load(home, kind, Head::LocalFeatures, opts)?;
        let mode = kind.default_layer().mode();
        let cfg = ExtractConfig { top_k: 1000, max_side: 640, mode, normalize: true, upscale_to: None };
        let out_dir = scratch.path().join("out");
        std::fs::create_dir_all(&out_dir)?;
        for &b in &a.batch {
            let single = image_tensor(&img);
            let views: Vec<_> = (0..b).map(|_| single.view()).collect();
            let input = ndarray::concatenate(ndarray::Axis(0), &views)?;
            let t_bare = time(a.iters, || bare.run(input.view()).map(|_| ()))? / b as f64;
            let paths = vec![image_path.clone(); b];
            let t_vpr = time(a.iters, || {
                vpr_backbone::pipeline::extract_images(&mut net, &paths, cfg, b, Default::default(), |i, r| {
                    let f = r.map_err(anyhow::Error::msg)?;
                    vpr_data::features::write(&out_dir.join(format!("{i}.npz")), &f)?;
                    Ok(())
                })
            })? / b as f64;
            let py = if have_python { python_ort(&onnx_path, opts.threads, b, a.iters, 480, 640) } else { None };
            let (py_s, ratio_s) = match py {
                Some(p) => {
                    let p = p / b as f64;
                    (format!("{:.1}", p * 1e3), format!("{:.2}x", t_vpr / (p + decode)))
                }
                None => ("-".into(), "-".into()),
            };
            println!(
                "{:<13} {:>5} | {:>9.1} {:>8.1} | {:>10.1} {:>9.1} {:>8.2}x | {:>11} {:>7}",
                kind.name(),
                b,
                t_vpr * 1e3,
                1.0 / t_vpr,
                t_bare * 1e3,
                decode * 1e3,
                t_vpr / (t_bare + decode),
                py_s,
                ratio_s
            );
        }
    }
    println!("vpr = decode + resize + normalise + infer + feature selection + .npz write, per image;");
    println!("bare = the same graph in a bare ONNX Runtime session (inference only); vpr/bare+ = vpr / (bare + decode).");
    if !have_python {
        println!("python column: `pip install onnxruntime==1.32.0 numpy` to add Python onnxruntime on the same graph.");
    } else {
        println!("python = Python onnxruntime on the same .onnx graph; ratio = vpr / (python + decode).");
    }
    Ok(())
}
