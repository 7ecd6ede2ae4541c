//! [`Scene`] to PNG: anti-aliased lines and dots by distance-to-shape coverage, text from the
//! compiled-in 8x8 bitmap font (ASCII; other characters print as '?').

use image::RgbImage;

use crate::scene::{text_width, Anchor, Rgb, Scene, Shape};

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn blend(&mut self, x: i64, y: i64, c: Rgb, a: f64) {
        if a <= 0.0 || x < 0 || y < 0 || x >= self.img.width() as i64 || y >= self.img.height() as i64 {
            return;
        }
        let p = self.img.get_pixel_mut(x as u32, y as u32);
        let a = a.min(1.0);
        for (ch, v) in p.0.iter_mut().zip([c.0, c.1, c.2]) {
            *ch = (*ch as f64 * (1.0 - a) + v as f64 * a).round() as u8;
        }
    }

    fn segment(&mut self, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: Rgb, width: f64) {
        let hw = width / 2.0;
        let (dx, dy) = (x1 - x0, y1 - y0);
        let len2 = dx * dx + dy * dy;
        let pad = hw + 1.0;
        let (xa, xb) = ((x0.min(x1) - pad).floor() as i64, (x0.max(x1) + pad).ceil() as i64);
        let (ya, yb) = ((y0.min(y1) - pad).floor() as i64, (y0.max(y1) + pad).ceil() as i64);
        for y in ya..=yb {
            for x in xa..=xb {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let t = if len2 > 0.0 { (((px - x0) * dx + (py - y0) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
                let d = ((px - x0 - t * dx).powi(2) + (py - y0 - t * dy).powi(2)).sqrt();
                let cov = (hw + 0.5 - d).clamp(0.0, 1.0);
                // Max-blend within one segment would need a buffer; overlapping joins darken a
                // little, which is invisible at these widths.
                self.blend(x, y, c, cov);
            }
        }
    }

    fn polyline(&mut self, pts: &[(f64, f64)], c: Rgb, width: f64, dashed: bool) {
        if !dashed {
            for w in pts.windows(2) {
                self.segment(w[0], w[1], c, width);
            }
            return;
        }
        // Dashes of 4 widths on, 3 off, continued across vertices.
        let (on, off) = (width * 4.0, width * 3.0);
        let mut phase = 0.0;
        for w in pts.windows(2) {
            let ((x0, y0), (x1, y1)) = (w[0], w[1]);
            let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
            let mut s = 0.0;
            while s < len {
                let in_on = phase < on;
                let step = if in_on { on - phase } else { on + off - phase }.min(len - s);
                if in_on {
                    let a = (x0 + (x1 - x0) * s / len, y0 + (y1 - y0) * s / len);
                    let e = s + step;
                    let b = (x0 + (x1 - x0) * e / len, y0 + (y1 - y0) * e / len);
                    self.segment(a, b, c, width);
                }
                s += step;
                phase = (phase + step) % (on + off);
            }
        }
    }

    fn glyph(ch: char) -> [u8; 8] {
        let i = ch as usize;
        if i < 128 {
            font8x8::legacy::BASIC_LEGACY[i]
        } else if (0xA0..0x100).contains(&i) {
            font8x8::legacy::LATIN_LEGACY[i - 0xA0]
        } else {
            font8x8::legacy::BASIC_LEGACY[b'?' as usize]
        }
    }

    fn text(&mut self, x: f64, y: f64, text: &str, scale: u32, c: Rgb, anchor: Anchor, vertical: bool) {
        let w = text_width(text, scale);
        let start = match anchor {
            Anchor::Start => 0.0,
            Anchor::Middle => -w / 2.0,
            Anchor::End => -w,
        };
        let s = scale as i64;
        for (k, ch) in text.chars().enumerate() {
            let g = Self::glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 0 {
                        continue;
                    }
                    // Glyph-local pixel (u along the text, v across it, centred on y).
                    let u = (start + (k * 8 * scale as usize) as f64).round() as i64 + col * s;
                    let v = row as i64 * s - 4 * s;
                    for dy in 0..s {
                        for dx in 0..s {
                            let (px, py) = if vertical {
                                (x.round() as i64 + v + dy, y.round() as i64 - u - dx)
                            } else {
                                (x.round() as i64 + u + dx, y.round() as i64 + v + dy)
                            };
                            self.blend(px, py, c, 1.0);
                        }
                    }
                }
            }
        }
    }
}

/// Rasterise and encode as PNG bytes.
pub fn render_png(s: &Scene) -> std::io::Result<Vec<u8>> {
    let mut cv = Canvas { img: RgbImage::from_pixel(s.width, s.height, image::Rgb([255, 255, 255])) };
    for sh in &s.shapes {
        match sh {
            Shape::Polyline { pts, color, width, dashed } => cv.polyline(pts, *color, *width, *dashed),
            Shape::Rect { x, y, w, h, fill, stroke } => {
                if let Some(f) = fill {
                    for py in (y.round() as i64)..((y + h).round() as i64) {
                        for px in (x.round() as i64)..((x + w).round() as i64) {
                            cv.blend(px, py, *f, 1.0);
                        }
                    }
                }
                if let Some((c, sw)) = stroke {
                    // Strokes straddle the edge, as in SVG; pixel-aligned, so drawn as filled bands.
                    let hw = sw / 2.0;
                    let band = |cv: &mut Canvas, x0: f64, y0: f64, x1: f64, y1: f64| {
                        for py in (y0.round() as i64)..(y1.round() as i64).max(y0.round() as i64 + 1) {
                            for px in (x0.round() as i64)..(x1.round() as i64).max(x0.round() as i64 + 1) {
                                cv.blend(px, py, *c, 1.0);
                            }
                        }
                    };
                    band(&mut cv, x - hw, y - hw, x + w + hw, y + hw);
                    band(&mut cv, x - hw, y + h - hw, x + w + hw, y + h + hw);
                    band(&mut cv, x - hw, y - hw, x + hw, y + h + hw);
                    band(&mut cv, x + w - hw, y - hw, x + w + hw, y + h + hw);
                }
            }
            Shape::Circle { cx, cy, r, fill } => {
                for py in ((cy - r - 1.0).floor() as i64)..=((cy + r + 1.0).ceil() as i64) {
                    for px in ((cx - r - 1.0).floor() as i64)..=((cx + r + 1.0).ceil() as i64) {
                        let d = ((px as f64 + 0.5 - cx).powi(2) + (py as f64 + 0.5 - cy).powi(2)).sqrt();
                        cv.blend(px, py, *fill, (r + 0.5 - d).clamp(0.0, 1.0));
                    }
                }
            }
            Shape::Text { x, y, text, scale, color, anchor, vertical } => {
                cv.text(*x, *y, text, *scale, *color, *anchor, *vertical)
            }
            Shape::Image { x, y, img } => {
                for (ix, iy, p) in img.enumerate_pixels() {
                    cv.blend(x.round() as i64 + ix as i64, y.round() as i64 + iy as i64, Rgb(p.0[0], p.0[1], p.0[2]), 1.0);
                }
            }
        }
    }
    let mut out = Vec::new();
    image::DynamicImage::ImageRgb8(cv.img)
        .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .map_err(std::io::Error::other)?;
    Ok(out)
}
