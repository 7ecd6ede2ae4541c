//! Perspective views from an equirectangular panorama, by the exact pinhole model.
//!
//! The paper's database is made this way: every street-level panorama becomes 8 views (yaws 45
//! degrees apart) at pitch 10 degrees, 640x640. Each output pixel's ray is computed exactly (no
//! approximation by cube faces or tiles), rotated by the view's pitch and yaw, and looked up in the
//! panorama by its azimuth and elevation with bilinear interpolation. A panorama is usually much
//! sharper than the views cut from it (an 8192-px-wide panorama has ~4 pixels per view pixel at
//! FOV 90, 640 px), so each view pixel averages its footprint (antialiasing; without it thin
//! structures alias into noise the CNN then describes): the panorama is box-reduced once by the
//! whole pixel ratio at the view centre and looked up there ([`filtering`]), which costs about as
//! much as one lookup per pixel instead of `ratio^2`.
//!
//! Frames: the camera looks along +z with +x right and +y up; yaw turns it clockwise seen from
//! above (compass sense), pitch tilts it up. The panorama's centre column looks at its own
//! heading (`pano_heading_deg`, 0 = north when the panorama is north-aligned), columns run east to
//! the right, row 0 is straight up. A view's compass heading is `pano_heading + yaw`.

use image::RgbImage;
use rayon::prelude::*;

/// One perspective view to cut.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewSpec {
    /// Degrees clockwise from the panorama's centre column.
    pub yaw_deg: f64,
    /// Degrees above the horizon.
    pub pitch_deg: f64,
    /// Horizontal field of view, degrees (0 < fov < 180).
    pub fov_deg: f64,
    pub width: u32,
    pub height: u32,
}

impl ViewSpec {
    /// Focal length in pixels.
    pub fn focal_px(&self) -> f64 {
        f64::from(self.width) / 2.0 / (self.fov_deg.to_radians() / 2.0).tan()
    }

    fn check(&self) -> Result<(), String> {
        if !(self.fov_deg > 0.0 && self.fov_deg < 180.0) {
            return Err(format!("field of view {} degrees: must lie strictly between 0 and 180", self.fov_deg));
        }
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return Err(format!("view size {}x{}: each side must be 1..16384 px", self.width, self.height));
        }
        if !self.yaw_deg.is_finite() || !self.pitch_deg.is_finite() || self.pitch_deg.abs() > 90.0 {
            return Err(format!("yaw {} / pitch {}: pitch must lie within +-90 degrees", self.yaw_deg, self.pitch_deg));
        }
        Ok(())
    }

    /// The unit ray (camera rotated into the panorama frame: x east, y up, z north, relative to
    /// the panorama's centre heading) through pixel coordinates `(px, py)` (pixel centres at
    /// `i + 0.5`).
    pub fn ray(&self, px: f64, py: f64) -> [f64; 3] {
        Camera::new(self).ray(px, py)
    }

    /// Where the panorama direction `(azimuth, elevation)` (degrees, azimuth relative to the
    /// panorama centre) lands in the view, in pixel coordinates; `None` behind the camera.
    pub fn project(&self, azimuth_deg: f64, elevation_deg: f64) -> Option<(f64, f64)> {
        let (sa, ca) = azimuth_deg.to_radians().sin_cos();
        let (se, ce) = elevation_deg.to_radians().sin_cos();
        let (xw, yw, zw) = (ce * sa, se, ce * ca);
        // Inverse yaw, then inverse pitch.
        let (sy, cy) = self.yaw_deg.to_radians().sin_cos();
        let (x, z1) = (xw * cy - zw * sy, xw * sy + zw * cy);
        let (sp, cp) = self.pitch_deg.to_radians().sin_cos();
        let (y, z) = (yw * cp - z1 * sp, yw * sp + z1 * cp);
        if z <= 1e-12 {
            return None;
        }
        let f = self.focal_px();
        Some((f64::from(self.width) / 2.0 + f * x / z, f64::from(self.height) / 2.0 - f * y / z))
    }
}

/// A view's intrinsics and rotation, computed once per view rather than per ray.
struct Camera {
    f: f64,
    cx: f64,
    cy: f64,
    /// Columns: the camera's right, up and forward axes in the panorama frame.
    r: [[f64; 3]; 3],
}

impl Camera {
    fn new(v: &ViewSpec) -> Self {
        let (sp, cp) = v.pitch_deg.to_radians().sin_cos();
        let (sy, cy) = v.yaw_deg.to_radians().sin_cos();
        // Pitch about x (up positive), then yaw about the vertical (clockwise from above).
        let right = [cy, 0.0, -sy];
        let up = [-sp * sy, cp, -sp * cy];
        let fwd = [cp * sy, sp, cp * cy];
        Camera { f: v.focal_px(), cx: f64::from(v.width) / 2.0, cy: f64::from(v.height) / 2.0, r: [right, up, fwd] }
    }

    fn ray(&self, px: f64, py: f64) -> [f64; 3] {
        let x = (px - self.cx) / self.f;
        let y = -(py - self.cy) / self.f;
        let [r, u, f] = &self.r;
        let d = [x * r[0] + y * u[0] + f[0], x * r[1] + y * u[1] + f[1], x * r[2] + y * u[2] + f[2]];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        [d[0] / n, d[1] / n, d[2] / n]
    }
}

/// The views the paper cuts from each panorama: `yaws` headings evenly spaced from 0.
pub fn ring(yaws: usize, pitch_deg: f64, fov_deg: f64, size: u32) -> Vec<ViewSpec> {
    (0..yaws)
        .map(|k| ViewSpec { yaw_deg: 360.0 * k as f64 / yaws as f64, pitch_deg, fov_deg, width: size, height: size })
        .collect()
}

/// Checks that an image is shaped like an equirectangular panorama (width = 2 x height, within
/// 1 %).
pub fn check_equirectangular(w: u32, h: u32) -> Result<(), String> {
    let ratio = f64::from(w) / f64::from(h.max(1));
    if h < 2 || (ratio - 2.0).abs() > 0.02 {
        return Err(format!("{w}x{h} is not an equirectangular panorama (expected width = 2 x height)"));
    }
    Ok(())
}

/// Supersampling factor per axis: panorama pixels per view pixel at the view centre, rounded up
/// (1..=8).
pub fn supersampling(pano_width: u32, view: &ViewSpec) -> usize {
    let pano_px_per_rad = f64::from(pano_width) / std::f64::consts::TAU;
    (pano_px_per_rad / view.focal_px()).ceil().clamp(1.0, 8.0) as usize
}

/// Cuts one perspective view out of an equirectangular panorama (see [`render_views`]).
pub fn render(pano: &RgbImage, view: &ViewSpec, antialias: bool) -> Result<RgbImage, String> {
    Ok(render_views(pano, std::slice::from_ref(view), antialias)?.remove(0))
}

/// How a view is filtered: looked up in the panorama reduced by `mip` (box-averaged `mip x mip`
/// blocks), with `ss x ss` bilinear lookups per view pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Filtering {
    pub mip: u32,
    pub ss: usize,
}

/// The antialiasing of `view` cut from a panorama `pano_w x pano_h`: the panorama is first
/// reduced by the largest whole factor not above the pixel ratio that divides both sides (a box
/// filter over each view pixel's footprint, computed once per panorama), and what ratio is left
/// above 1.25 is covered by 2x2 lookups. A panorama whose sides no factor divides is supersampled
/// instead ([`supersampling`] lookups per axis).
pub fn filtering(pano_w: u32, pano_h: u32, view: &ViewSpec) -> Filtering {
    let ratio = f64::from(pano_w) / std::f64::consts::TAU / view.focal_px();
    let mut mip = (ratio.floor() as u32).clamp(1, 64);
    while mip > 1 && (!pano_w.is_multiple_of(mip) || !pano_h.is_multiple_of(mip)) {
        mip -= 1;
    }
    if mip == 1 {
        return Filtering { mip: 1, ss: supersampling(pano_w, view) };
    }
    let rest = ratio / f64::from(mip);
    Filtering { mip, ss: if rest > 1.25 { 2 } else { 1 } }
}

/// Cuts perspective views out of an equirectangular panorama. With `antialias` each view pixel
/// averages its footprint in the panorama ([`filtering`]); otherwise one bilinear lookup per pixel.
pub fn render_views(pano: &RgbImage, views: &[ViewSpec], antialias: bool) -> Result<Vec<RgbImage>, String> {
    let (pw, ph) = pano.dimensions();
    check_equirectangular(pw, ph)?;
    let mut mips: Vec<(u32, RgbImage)> = Vec::new();
    let mut out = Vec::with_capacity(views.len());
    for view in views {
        view.check()?;
        let f = if antialias { filtering(pw, ph, view) } else { Filtering { mip: 1, ss: 1 } };
        if f.mip > 1 && !mips.iter().any(|(k, _)| *k == f.mip) {
            mips.push((f.mip, box_reduce(pano, f.mip)));
        }
        let src = if f.mip > 1 { &mips.iter().find(|(k, _)| *k == f.mip).expect("just made").1 } else { pano };
        out.push(sample_view(src, view, f.ss));
    }
    Ok(out)
}

/// The panorama reduced by `k` in each direction, every output pixel the mean of a `k x k` block
/// (both sides are multiples of `k`).
fn box_reduce(pano: &RgbImage, k: u32) -> RgbImage {
    let (w, h) = pano.dimensions();
    let (ow, oh) = (w / k, h / k);
    let src = pano.as_raw();
    let k = k as usize;
    let mut out = vec![0u8; ow as usize * oh as usize * 3];
    let norm = 1.0 / (k * k) as f32;
    out.par_chunks_mut(ow as usize * 3).enumerate().for_each(|(oy, row)| {
        let mut acc = vec![0u32; ow as usize * 3];
        for y in oy * k..(oy + 1) * k {
            let line = &src[y * w as usize * 3..(y + 1) * w as usize * 3];
            for (ox, a) in acc.chunks_mut(3).enumerate() {
                for px in line[ox * k * 3..(ox + 1) * k * 3].chunks(3) {
                    a[0] += u32::from(px[0]);
                    a[1] += u32::from(px[1]);
                    a[2] += u32::from(px[2]);
                }
            }
        }
        for (o, a) in row.iter_mut().zip(&acc) {
            *o = (*a as f32 * norm).round() as u8;
        }
    });
    RgbImage::from_raw(ow, oh, out).expect("sized above")
}

fn sample_view(pano: &RgbImage, view: &ViewSpec, s: usize) -> RgbImage {
    let (pw, ph) = pano.dimensions();
    let cam = Camera::new(view);
    let (w, h) = (view.width as usize, view.height as usize);
    let mut out = vec![0u8; w * h * 3];
    let src = pano.as_raw();
    let (pwf, phf) = (f64::from(pw), f64::from(ph));
    let inv = std::f64::consts::FRAC_1_PI;
    out.par_chunks_mut(w * 3).enumerate().for_each(|(j, row)| {
        let mut acc = vec![[0f32; 3]; w];
        for sj in 0..s {
            let py = j as f64 + (sj as f64 + 0.5) / s as f64;
            for (i, a) in acc.iter_mut().enumerate() {
                for si in 0..s {
                    let px = i as f64 + (si as f64 + 0.5) / s as f64;
                    let [x, y, z] = cam.ray(px, py);
                    // Azimuth in [-pi, pi] (0 = panorama centre), elevation in [-pi/2, pi/2].
                    let u = (x.atan2(z) * 0.5 * inv + 0.5) * pwf - 0.5;
                    let v = (0.5 - y.clamp(-1.0, 1.0).asin() * inv) * phf - 0.5;
                    let c = bilinear(src, pw as usize, ph as usize, u, v);
                    a[0] += c[0];
                    a[1] += c[1];
                    a[2] += c[2];
                }
            }
        }
        let norm = 1.0 / (s * s) as f32;
        for (i, a) in acc.iter().enumerate() {
            for c in 0..3 {
                row[3 * i + c] = (a[c] * norm).round().clamp(0.0, 255.0) as u8;
            }
        }
    });
    RgbImage::from_raw(view.width, view.height, out).expect("sized above")
}

/// Bilinear lookup at continuous pixel coordinates (pixel centres at integers), wrapping
/// horizontally (the panorama closes on itself) and clamping vertically.
fn bilinear(src: &[u8], w: usize, h: usize, u: f64, v: f64) -> [f32; 3] {
    let x0 = u.floor();
    let y0 = v.floor();
    let (fx, fy) = ((u - x0) as f32, (v - y0) as f32);
    let wrap = |x: f64| (x as i64).rem_euclid(w as i64) as usize;
    let clampy = |y: f64| (y.max(0.0) as usize).min(h - 1);
    let (xa, xb) = (wrap(x0), wrap(x0 + 1.0));
    let (ya, yb) = (clampy(y0), clampy(y0 + 1.0));
    let px = |x: usize, y: usize, c: usize| f32::from(src[(y * w + x) * 3 + c]);
    let mut o = [0f32; 3];
    for (c, oc) in o.iter_mut().enumerate() {
        let top = px(xa, ya, c) * (1.0 - fx) + px(xb, ya, c) * fx;
        let bot = px(xa, yb, c) * (1.0 - fx) + px(xb, yb, c) * fx;
        *oc = top * (1.0 - fy) + bot * fy;
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A synthetic panorama whose pixel colour encodes its own direction: red = azimuth, green =
    /// elevation, blue = 0, plus dark meridian and parallel lines every 15 degrees.
    fn direction_panorama(w: u32) -> RgbImage {
        let h = w / 2;
        RgbImage::from_fn(w, h, |x, y| {
            let az = (f64::from(x) + 0.5) / f64::from(w) * 360.0 - 180.0;
            let el = 90.0 - (f64::from(y) + 0.5) / f64::from(h) * 180.0;
            // Lines 3 panorama pixels wide, so they survive the antialiasing of a coarser view.
            let line = (az.rem_euclid(15.0) < 3.0 * 360.0 / f64::from(w)) || (el.rem_euclid(15.0) < 3.0 * 180.0 / f64::from(h));
            if line {
                image::Rgb([0, 0, 255])
            } else {
                image::Rgb([((az + 180.0) / 360.0 * 255.0) as u8, ((el + 90.0) / 180.0 * 255.0) as u8, 0])
            }
        })
    }

    #[test]
    fn a_known_direction_lands_at_the_right_pixel() {
        let pano = direction_panorama(4096);
        let view = ViewSpec { yaw_deg: 37.0, pitch_deg: 8.0, fov_deg: 90.0, width: 320, height: 320 };
        let img = render(&pano, &view, true).unwrap();
        // The view centre looks at azimuth 37, elevation 8 (off the drawn lines): red ~
        // (217/360)*255, green ~ (98/180)*255.
        let c = img.get_pixel(160, 160);
        assert!((f64::from(c[0]) - 217.0 / 360.0 * 255.0).abs() <= 2.0, "{c:?}");
        assert!((f64::from(c[1]) - 98.0 / 180.0 * 255.0).abs() <= 2.0, "{c:?}");
        assert_eq!(c[2], 0);
        // And a direction away from the centre lands where the projection says.
        let (px, py) = view.project(67.0, 23.0).unwrap();
        let c = img.get_pixel(px as u32, py as u32);
        assert!((f64::from(c[0]) - 247.0 / 360.0 * 255.0).abs() <= 3.0, "{c:?} at {px},{py}");
        assert!((f64::from(c[1]) - 113.0 / 180.0 * 255.0).abs() <= 3.0, "{c:?} at {px},{py}");
        // ray() and project() are inverse to each other.
        let r = view.ray(100.5, 40.5);
        let az = r[0].atan2(r[2]).to_degrees();
        let el = r[1].asin().to_degrees();
        let (x, y) = view.project(az, el).unwrap();
        assert!((x - 100.5).abs() < 1e-9 && (y - 40.5).abs() < 1e-9);
    }

    #[test]
    fn great_circles_stay_straight() {
        // A meridian (azimuth = const) is a great circle: in a pinhole view it must be a straight
        // line, whatever the pitch. Points of the meridian az = 45 (inside the view's field),
        // projected, must be collinear; and the rendered blue line must follow them.
        let pano = direction_panorama(4096);
        let view = ViewSpec { yaw_deg: 40.0, pitch_deg: 10.0, fov_deg: 90.0, width: 400, height: 400 };
        let img = render(&pano, &view, true).unwrap();
        let pts: Vec<(f64, f64)> = (-30..=40).step_by(5).filter_map(|e| view.project(45.0, f64::from(e))).collect();
        let (a, b) = (pts[0], *pts.last().unwrap());
        for p in &pts {
            let cross = (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0);
            let dist = cross.abs() / ((b.0 - a.0).hypot(b.1 - a.1));
            assert!(dist < 1e-6, "meridian point {p:?} off the line by {dist}");
        }
        for p in &pts {
            let (x, y) = (p.0.round() as i64, p.1.round() as i64);
            if !(2..398).contains(&x) || !(2..398).contains(&y) {
                continue;
            }
            // The line pixel (or a neighbour) is blue-dominated.
            let blue = (-1..=1).any(|dx| {
                let c = img.get_pixel((x + dx) as u32, y as u32);
                c[2] > 60 && c[2] > c[0] / 2
            });
            assert!(blue, "no line at {x},{y}");
        }
    }

    #[test]
    fn a_view_across_the_seam_wraps_around() {
        // A view looking backwards (yaw 180) straddles the panorama's left/right edge.
        let pano = direction_panorama(2048);
        let view = ViewSpec { yaw_deg: 180.0, pitch_deg: 0.0, fov_deg: 60.0, width: 64, height: 64 };
        let img = render(&pano, &view, true).unwrap();
        // No pixel is left empty.
        assert!(img.pixels().all(|p| p[0] > 0 || p[1] > 0 || p[2] > 0));
        // Left of centre the view sees azimuths just below +180 (red near 255), right of it the
        // panorama's other edge, just above -180 (red near 0): the view runs on across the edge.
        let red = |cols: std::ops::Range<u32>| {
            let n = cols.len() as f64 * 64.0;
            cols.flat_map(|x| (0..64).map(move |y| (x, y))).map(|(x, y)| f64::from(img.get_pixel(x, y)[0])).sum::<f64>() / n
        };
        let (left, right) = (red(24..31), red(33..40));
        assert!(left > 150.0 && right < 60.0, "mean red left of the seam {left}, right {right}");
    }

    #[test]
    fn bad_input_is_refused() {
        let pano = RgbImage::new(300, 200);
        let view = ViewSpec { yaw_deg: 0.0, pitch_deg: 0.0, fov_deg: 90.0, width: 8, height: 8 };
        assert!(render(&pano, &view, true).unwrap_err().contains("not an equirectangular"));
        let pano = RgbImage::new(400, 200);
        let bad = ViewSpec { fov_deg: 180.0, ..view };
        assert!(render(&pano, &bad, true).unwrap_err().contains("field of view"));
    }

    #[test]
    fn antialiasing_removes_what_a_single_lookup_aliases() {
        // A one-pixel checkerboard: its true average is mid-grey everywhere; single lookups per
        // view pixel alias it into a pattern of black and white.
        let pano = RgbImage::from_fn(4096, 2048, |x, y| if (x + y) % 2 == 0 { image::Rgb([255; 3]) } else { image::Rgb([0; 3]) });
        let view = ring(8, 10.0, 90.0, 160)[1];
        let spread = |img: &RgbImage| {
            let v: Vec<f64> = img.pixels().map(|p| f64::from(p[0])).collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            (m, (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / v.len() as f64).sqrt())
        };
        let (m_aa, sd_aa) = spread(&render(&pano, &view, true).unwrap());
        let (_, sd_plain) = spread(&render(&pano, &view, false).unwrap());
        assert!((m_aa - 127.5).abs() < 3.0 && sd_aa < 8.0, "antialiased: mean {m_aa}, sd {sd_aa}");
        assert!(sd_plain > 4.0 * sd_aa, "plain sd {sd_plain} vs antialiased {sd_aa}");
        // It took the box-reduced path.
        let f = filtering(4096, 2048, &view);
        assert!(f.mip > 1, "{f:?}");
    }

    #[test]
    fn the_box_reduced_path_matches_supersampling() {
        let pano = direction_panorama(4096);
        let view = ViewSpec { yaw_deg: 100.0, pitch_deg: 10.0, fov_deg: 90.0, width: 160, height: 160 };
        let f = filtering(4096, 2048, &view);
        assert_eq!(f, Filtering { mip: 8, ss: 1 }, "4096 / 2pi / 80 = 8.1");
        let fast = render(&pano, &view, true).unwrap();
        let slow = sample_view(&pano, &view, supersampling(4096, &view));
        let mean: f64 = fast.as_raw().iter().zip(slow.as_raw()).map(|(a, b)| f64::from(a.abs_diff(*b))).sum::<f64>() / fast.as_raw().len() as f64;
        assert!(mean < 6.0, "mean difference {mean}");
    }

    #[test]
    fn supersampling_follows_the_resolution_ratio() {
        let v = ring(8, 10.0, 90.0, 640)[0];
        assert_eq!(supersampling(8192, &v), 5); // 8192 / 2pi / 320 = 4.07
        assert_eq!(supersampling(2048, &v), 2);
        assert_eq!(supersampling(1024, &v), 1);
    }
}
