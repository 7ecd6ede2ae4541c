//! A tiny vector scene — lines, rectangles, dots, text, embedded pictures — drawn once and written
//! both as SVG and as PNG, so the two files of every figure show the same thing.
//!
//! Text uses the 8x8 bitmap font of the `font8x8` crate, which is compiled into vpr: no system
//! font is needed to rasterise a PNG. The SVG names a monospace font and stretches each string to
//! the bitmap font's width, so the layout is identical in both.

use std::sync::Arc;

/// An sRGB colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgb(pub u8, pub u8, pub u8);

impl Rgb {
    pub const WHITE: Rgb = Rgb(255, 255, 255);
    pub const BLACK: Rgb = Rgb(0, 0, 0);
    pub const GREY: Rgb = Rgb(150, 150, 150);
    pub const LIGHT: Rgb = Rgb(225, 225, 225);
    pub const GREEN: Rgb = Rgb(30, 160, 60);
    pub const RED: Rgb = Rgb(215, 40, 40);

    pub fn hex(self) -> String {
        format!("#{:02x}{:02x}{:02x}", self.0, self.1, self.2)
    }
}

/// A palette of distinguishable line colours (Tableau 10).
pub const PALETTE: [Rgb; 10] = [
    Rgb(31, 119, 180),
    Rgb(255, 127, 14),
    Rgb(44, 160, 44),
    Rgb(214, 39, 40),
    Rgb(148, 103, 189),
    Rgb(140, 86, 75),
    Rgb(227, 119, 194),
    Rgb(127, 127, 127),
    Rgb(188, 189, 34),
    Rgb(23, 190, 207),
];

/// Horizontal placement of a text relative to its x.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Anchor {
    Start,
    Middle,
    End,
}

/// One drawing element. Coordinates are pixels, y down.
#[derive(Debug, Clone)]
pub enum Shape {
    Polyline { pts: Vec<(f64, f64)>, color: Rgb, width: f64, dashed: bool },
    Rect { x: f64, y: f64, w: f64, h: f64, fill: Option<Rgb>, stroke: Option<(Rgb, f64)> },
    Circle { cx: f64, cy: f64, r: f64, fill: Rgb },
    /// `y` is the vertical centre of the text; `scale` multiplies the 8 px font; `vertical`
    /// turns it 90 degrees counter-clockwise around (x, y).
    Text { x: f64, y: f64, text: String, scale: u32, color: Rgb, anchor: Anchor, vertical: bool },
    /// A picture, already resized to w x h pixels.
    Image { x: f64, y: f64, img: Arc<image::RgbImage> },
}

/// A figure: size, background and shapes in drawing order.
#[derive(Debug, Clone)]
pub struct Scene {
    pub width: u32,
    pub height: u32,
    pub shapes: Vec<Shape>,
}

/// Pixel width of `text` at `scale` in the bitmap font.
pub fn text_width(text: &str, scale: u32) -> f64 {
    (text.chars().count() as u32 * 8 * scale) as f64
}

impl Scene {
    pub fn new(width: u32, height: u32) -> Self {
        let mut s = Scene { width, height, shapes: Vec::new() };
        s.rect(0.0, 0.0, width as f64, height as f64, Some(Rgb::WHITE), None);
        s
    }
    pub fn line(&mut self, pts: Vec<(f64, f64)>, color: Rgb, width: f64, dashed: bool) {
        self.shapes.push(Shape::Polyline { pts, color, width, dashed });
    }
    pub fn rect(&mut self, x: f64, y: f64, w: f64, h: f64, fill: Option<Rgb>, stroke: Option<(Rgb, f64)>) {
        self.shapes.push(Shape::Rect { x, y, w, h, fill, stroke });
    }
    pub fn circle(&mut self, cx: f64, cy: f64, r: f64, fill: Rgb) {
        self.shapes.push(Shape::Circle { cx, cy, r, fill });
    }
    pub fn text(&mut self, x: f64, y: f64, text: impl Into<String>, scale: u32, anchor: Anchor) {
        self.shapes.push(Shape::Text { x, y, text: text.into(), scale, color: Rgb::BLACK, anchor, vertical: false });
    }
    pub fn text_colored(&mut self, x: f64, y: f64, text: impl Into<String>, scale: u32, anchor: Anchor, color: Rgb) {
        self.shapes.push(Shape::Text { x, y, text: text.into(), scale, color, anchor, vertical: false });
    }
    pub fn vtext(&mut self, x: f64, y: f64, text: impl Into<String>, scale: u32) {
        self.shapes.push(Shape::Text { x, y, text: text.into(), scale, color: Rgb::BLACK, anchor: Anchor::Middle, vertical: true });
    }
    pub fn image(&mut self, x: f64, y: f64, img: Arc<image::RgbImage>) {
        self.shapes.push(Shape::Image { x, y, img });
    }

    /// Write `<stem>.png` and `<stem>.svg` (atomically).
    pub fn save(&self, stem: &std::path::Path) -> std::io::Result<()> {
        let png = crate::raster::render_png(self)?;
        vpr_data::write_atomic(&stem.with_extension("png"), &png)?;
        vpr_data::write_atomic(&stem.with_extension("svg"), crate::svg::render(self).as_bytes())
    }
}

/// Shorten `s` to at most `max` characters (ASCII "..", since the bitmap font has no ellipsis).
pub fn clip(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        s.to_string()
    } else {
        let keep: String = s.chars().take(max.saturating_sub(2)).collect();
        format!("{keep}..")
    }
}
