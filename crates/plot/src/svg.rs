//! [`Scene`] to SVG text. Pictures are embedded as base64 PNG so the file stands alone.

use std::fmt::Write;

use crate::scene::{text_width, Anchor, Scene, Shape};

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// Standard base64 (RFC 4648) — the only use is data URIs, not worth a dependency.
pub fn base64(bytes: &[u8]) -> String {
    const T: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let n = (c[0] as u32) << 16 | (*c.get(1).unwrap_or(&0) as u32) << 8 | *c.get(2).unwrap_or(&0) as u32;
        for i in 0..4 {
            if i <= c.len() {
                out.push(T[(n >> (18 - 6 * i) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

pub fn render(s: &Scene) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">"#,
        w = s.width,
        h = s.height
    );
    for sh in &s.shapes {
        let _ = match sh {
            Shape::Polyline { pts, color, width, dashed } => {
                let p: Vec<String> = pts.iter().map(|(x, y)| format!("{x:.1},{y:.1}")).collect();
                let dash = if *dashed { format!(r#" stroke-dasharray="{:.0},{:.0}""#, width * 4.0, width * 3.0) } else { String::new() };
                writeln!(
                    o,
                    r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="{width}" stroke-linejoin="round"{dash}/>"#,
                    p.join(" "),
                    color.hex()
                )
            }
            Shape::Rect { x, y, w, h, fill, stroke } => {
                let f = fill.map_or("none".to_string(), |c| c.hex());
                let st = stroke.map_or(String::new(), |(c, w)| format!(r#" stroke="{}" stroke-width="{w}""#, c.hex()));
                writeln!(o, r#"<rect x="{x:.1}" y="{y:.1}" width="{w:.1}" height="{h:.1}" fill="{f}"{st}/>"#)
            }
            Shape::Circle { cx, cy, r, fill } => {
                writeln!(o, r#"<circle cx="{cx:.1}" cy="{cy:.1}" r="{r:.1}" fill="{}"/>"#, fill.hex())
            }
            Shape::Text { x, y, text, scale, color, anchor, vertical } => {
                let a = match anchor {
                    Anchor::Start => "start",
                    Anchor::Middle => "middle",
                    Anchor::End => "end",
                };
                let rot = if *vertical { format!(r#" transform="rotate(-90 {x:.1} {y:.1})""#) } else { String::new() };
                writeln!(
                    o,
                    r#"<text x="{x:.1}" y="{y:.1}" font-family="DejaVu Sans Mono, Menlo, Consolas, monospace" font-size="{}" fill="{}" text-anchor="{a}" dominant-baseline="central" textLength="{:.0}" lengthAdjust="spacingAndGlyphs"{rot}>{}</text>"#,
                    10 * scale,
                    color.hex(),
                    text_width(text, *scale),
                    esc(text)
                )
            }
            Shape::Image { x, y, img } => {
                let mut png = Vec::new();
                let ok = image::DynamicImage::ImageRgb8((**img).clone())
                    .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
                    .is_ok();
                if ok {
                    writeln!(
                        o,
                        r#"<image x="{x:.1}" y="{y:.1}" width="{}" height="{}" href="data:image/png;base64,{}"/>"#,
                        img.width(),
                        img.height(),
                        base64(&png)
                    )
                } else {
                    Ok(())
                }
            }
        };
    }
    o.push_str("</svg>\n");
    o
}

#[cfg(test)]
mod tests {
    #[test]
    fn base64_vectors() {
        assert_eq!(super::base64(b""), "");
        assert_eq!(super::base64(b"f"), "Zg==");
        assert_eq!(super::base64(b"fo"), "Zm8=");
        assert_eq!(super::base64(b"foobar"), "Zm9vYmFy");
    }
}
