//! `vpr bench crop`: panorama -> perspective views beside PyPI `py360convert` on the same
//! panorama and angles (the paper's ring: 8 yaws at pitch 10 degrees, FOV 90, 640x640).
//!
//! Geometry is compared with antialiasing off, so both sides do one bilinear lookup per pixel
//! and the pixel differences measure where each looks, not how it filters. py360convert places
//! the centres of the edge pixels on the field-of-view boundary (focal length `(W-1)/2 /
//! tan(fov/2)`); vpr places the image edges there (`W/2 / tan(fov/2)`, the pinhole camera a
//! network's training views come from), so for the comparison vpr is given the field of view that
//! yields py360convert's focal length. vpr's default (antialiased) rendering is timed as well.
//! py360convert uses OpenCV's `remap` when `opencv-python-headless` is installed (its fastest
//! path; the bench prints which) and is otherwise single-threaded scipy.

use anyhow::{bail, Context, Result};
use clap::Args;
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use vpr_collect::crop::{filtering, render_views, ring, ViewSpec};

#[derive(Args, Clone, Debug)]
pub struct BenchCropArgs {
    /// An equirectangular panorama to use (default: a generated 8192 x 4096 one with texture at
    /// every scale).
    #[arg(long)]
    pub panorama: Option<PathBuf>,
    /// Width of the generated panorama (height = width / 2).
    #[arg(long, default_value_t = 8192)]
    pub width: u32,
    /// View side in pixels.
    #[arg(long, default_value_t = 640)]
    pub size: u32,
    /// Timed runs (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub reps: usize,
    /// Python with py360convert and numpy (opencv-python-headless makes py360convert faster).
    #[arg(long, default_value = "python3")]
    pub python: String,
    /// Skip the py360convert side.
    #[arg(long)]
    pub no_python: bool,
}

/// A panorama with structure at every scale: smooth colour over the sphere, sharp edges every 5
/// degrees and fine hashed texture, so both misplaced lookups and aliasing show.
fn generated_panorama(w: u32) -> image::RgbImage {
    let h = w / 2;
    let mut img = image::RgbImage::new(w, h);
    img.as_mut().par_chunks_mut(w as usize * 3).enumerate().for_each(|(y, row)| {
        let el = 90.0 - (y as f64 + 0.5) / f64::from(h) * 180.0;
        for x in 0..w as usize {
            let az = (x as f64 + 0.5) / f64::from(w) * 360.0 - 180.0;
            let mut hsh = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
            hsh ^= hsh >> 29;
            let noise = (hsh & 63) as f64;
            let edge = if (az.rem_euclid(5.0) < 2.5) ^ (el.rem_euclid(5.0) < 2.5) { 60.0 } else { 0.0 };
            let r = 80.0 + 60.0 * (az.to_radians() * 3.0).sin() + edge + noise * 0.5;
            let g = 100.0 + 70.0 * (el.to_radians() * 2.0).cos() + noise * 0.5;
            let b = 120.0 + 50.0 * ((az + el).to_radians() * 5.0).sin() + edge * 0.5;
            row[3 * x] = r.clamp(0.0, 255.0) as u8;
            row[3 * x + 1] = g.clamp(0.0, 255.0) as u8;
            row[3 * x + 2] = b.clamp(0.0, 255.0) as u8;
        }
    });
    img
}

fn median_s(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

pub fn crop_bench(a: BenchCropArgs) -> Result<()> {
    let load_before = crate::load_average();
    let pano = match &a.panorama {
        Some(p) => vpr_data::load_rgb(p, vpr_collect::panoramas::PANORAMA_LIMITS).map_err(|e| anyhow::anyhow!("{e}"))?,
        None => generated_panorama(a.width),
    };
    let (pw, ph) = pano.dimensions();
    vpr_collect::crop::check_equirectangular(pw, ph).map_err(|e| anyhow::anyhow!(e))?;
    let views = ring(8, 10.0, 90.0, a.size);
    // The field of view whose focal length W/2/tan(f/2) equals py360convert's (W-1)/2/tan(90/2).
    let w = f64::from(a.size);
    let fov_eq = 2.0 * (w / (w - 1.0) * (45f64).to_radians().tan()).atan().to_degrees();
    let views_eq: Vec<ViewSpec> = views.iter().map(|v| ViewSpec { fov_deg: fov_eq, ..*v }).collect();
    let threads = rayon::current_num_threads();
    let pool1 = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let render_all = |vs: &[ViewSpec], aa: bool| -> Vec<image::RgbImage> { render_views(&pano, vs, aa).expect("valid views") };
    let t_plain_1 = pool1.install(|| median_s(a.reps, || drop(render_all(&views_eq, false))));
    let t_plain_n = median_s(a.reps, || drop(render_all(&views_eq, false)));
    let t_aa_1 = pool1.install(|| median_s(a.reps, || drop(render_all(&views, true))));
    let t_aa_n = median_s(a.reps, || drop(render_all(&views, true)));
    let ours = render_all(&views_eq, false);
    let f = filtering(pw, ph, &views[0]);
    let filt = if f.mip > 1 {
        format!("box-reduced by {} (once per panorama), {} lookup(s) per pixel", f.mip, f.ss * f.ss)
    } else {
        format!("{}x{} supersampled", f.ss, f.ss)
    };

    let mut s = String::new();
    let _ = writeln!(
        s,
        "## Panorama {}x{} ({}) -> 8 views, yaws 0..315, pitch 10, FOV 90, {}x{}",
        pw,
        ph,
        a.panorama.as_ref().map_or("generated".to_string(), |p| p.display().to_string()),
        a.size,
        a.size
    );
    let _ = writeln!(s, "| engine | filtering | threads | s for 8 views | views/s | x (py360convert / this) | max / mean abs diff vs py360convert |");
    let _ = writeln!(s, "|---|---|---|---|---|---|---|");
    let mut py: Option<(f64, String, Vec<image::RgbImage>)> = None;
    let mut note = None;
    if !a.no_python {
        match python_side(&a, &pano, &views) {
            Ok(r) => py = Some(r),
            Err(e) => note = Some(format!("py360convert side not run: {e:#}")),
        }
    }
    let diff = |mine: &[image::RgbImage]| -> String {
        let Some((_, _, theirs)) = &py else { return String::new() };
        let (mut max, mut sum, mut n) = (0u8, 0u64, 0u64);
        for (m, t) in mine.iter().zip(theirs) {
            for (x, y) in m.as_raw().iter().zip(t.as_raw()) {
                let d = x.abs_diff(*y);
                max = max.max(d);
                sum += u64::from(d);
                n += 1;
            }
        }
        format!("{max} / {:.3}", sum as f64 / n.max(1) as f64)
    };
    let ratio = |t: f64| py.as_ref().map_or(String::new(), |(pt, _, _)| format!("{:.2}", pt / t));
    let aa = render_all(&views, true);
    let (d_plain, d_aa) = (diff(&ours), diff(&aa));
    for (thr, t) in [(1, t_plain_1), (threads, t_plain_n)] {
        let _ = writeln!(s, "| vpr (FOV matched to py360convert's focal length) | bilinear | {thr} | {t:.3} | {:.1} | {} | {d_plain} |", 8.0 / t, ratio(t));
    }
    for (thr, t) in [(1, t_aa_1), (threads, t_aa_n)] {
        let _ = writeln!(s, "| vpr default (antialiased) | {filt} | {thr} | {t:.3} | {:.1} | {} | {d_aa} |", 8.0 / t, ratio(t));
    }
    if let Some((t, backend, _)) = &py {
        let _ = writeln!(s, "| {backend} | bilinear | (see note) | {t:.3} | {:.1} | 1.00 | 0 / 0 |", 8.0 / t);
    }
    if let Some(n) = note {
        let _ = writeln!(s, "note: {n}");
    }
    let _ = writeln!(s, "The first rows compare geometry: one bilinear lookup per pixel on both sides (differences of a level or two come from OpenCV's 1/32-pixel fixed-point maps). The default rows average each view pixel's footprint in the panorama ({filt}), which is what `vpr dataset crop` writes; their difference from py360convert is the aliasing it removes.");
    let _ = writeln!(s, "load average before: {load_before}, after: {}", crate::load_average());
    println!("{s}");
    Ok(())
}

/// Runs py360convert on the same panorama and views: (median seconds, backend, views).
fn python_side(a: &BenchCropArgs, pano: &image::RgbImage, views: &[ViewSpec]) -> Result<(f64, String, Vec<image::RgbImage>)> {
    match std::process::Command::new(&a.python).args(["-c", "import py360convert, numpy"]).output() {
        Ok(o) if o.status.success() => {}
        Ok(o) => bail!(
            "`{} -c 'import py360convert, numpy'` failed ({}); install with `pip install py360convert opencv-python-headless`",
            a.python,
            String::from_utf8_lossy(&o.stderr).lines().last().unwrap_or("")
        ),
        Err(e) => bail!("cannot run {}: {e}", a.python),
    }
    let dir = tempfile::Builder::new().prefix("vpr-bench-crop-").tempdir()?;
    let (w, h) = pano.dimensions();
    vpr_data::npy::write(&dir.path().join("pano.npy"), &[h as usize, w as usize, 3], pano.as_raw()).context("writing pano.npy")?;
    let conf = serde_json::json!({
        "reps": a.reps,
        "views": views.iter().map(|v| {
            let u = if v.yaw_deg > 180.0 { v.yaw_deg - 360.0 } else { v.yaw_deg };
            serde_json::json!({"u": u, "v": v.pitch_deg, "fov": v.fov_deg, "w": v.width, "h": v.height})
        }).collect::<Vec<_>>(),
    });
    std::fs::write(dir.path().join("config.json"), serde_json::to_vec(&conf)?)?;
    let script = crate::scripts::path("py360_crop.py")?;
    let out = std::process::Command::new(&a.python).arg(&script).arg(dir.path()).output().with_context(|| format!("running {}", script.display()))?;
    if !out.status.success() {
        bail!("{} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    }
    let res: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("py360_results.json"))?)?;
    let mut imgs = Vec::new();
    for (i, v) in views.iter().enumerate() {
        let (shape, data) = vpr_data::npy::read::<u8>(&dir.path().join(format!("py360_{i}.npy")))?;
        if shape != [v.height as usize, v.width as usize, 3] {
            bail!("py360convert view {i} has shape {shape:?}");
        }
        imgs.push(image::RgbImage::from_raw(v.width, v.height, data).context("view buffer")?);
    }
    let backend = format!(
        "py360convert {} ({}{})",
        res["version"].as_str().unwrap_or("?"),
        res["backend"].as_str().unwrap_or("?"),
        res["cv2_threads"].as_i64().map_or(String::new(), |t| format!(", OpenCV threads {t}"))
    );
    Ok((res["seconds"].as_f64().unwrap_or(f64::NAN), backend, imgs))
}
