//! Line charts (Recall@N, Precision@N, recall against D): axes with ticks and grid, one line per
//! method, a legend beside the plot.

use crate::scene::{clip, text_width, Anchor, Rgb, Scene};

/// One line.
#[derive(Debug, Clone)]
pub struct Series {
    pub label: String,
    pub color: Rgb,
    pub dashed: bool,
    /// Points in data units; non-finite y values break the line.
    pub points: Vec<(f64, f64)>,
}

/// A chart description.
#[derive(Debug, Clone)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
    pub x_ticks: Vec<f64>,
    pub y_ticks: Vec<f64>,
    /// Format y ticks as percentages.
    pub y_percent: bool,
    pub series: Vec<Series>,
    /// Mark each point with a dot (for curves with few points).
    pub markers: bool,
}

const LEGEND_CHARS: usize = 30;

fn fmt_tick(v: f64) -> String {
    if (v - v.round()).abs() < 1e-9 {
        format!("{}", v.round() as i64)
    } else {
        format!("{v:.1}")
    }
}

/// Even ticks over `lo..=hi` at a "nice" step (1, 2 or 5 times a power of ten), about `n` of them.
pub fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !(hi > lo) {
        return vec![lo];
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let p = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * p).find(|s| *s >= raw).unwrap_or(10.0 * p);
    let (a, b) = ((lo / step - 1e-9).ceil() as i64, (hi / step + 1e-9).floor() as i64);
    // k * step, rounded to 12 digits so 3 x 0.2 prints as 0.6.
    (a..=b).map(|k| (k as f64 * step * 1e12).round() / 1e12).collect()
}

impl LineChart {
    pub fn render(&self) -> Scene {
        let longest = self.series.iter().map(|s| clip(&s.label, LEGEND_CHARS).len()).max().unwrap_or(0);
        let legend_w = 70.0 + text_width(&"x".repeat(longest), 2);
        let (left, top, bottom) = (100.0, 60.0, 80.0);
        let plot_w = 720.0;
        let plot_h = 460.0;
        let width = (left + plot_w + 30.0 + legend_w + 20.0) as u32;
        let height = ((top + plot_h + bottom) as u32).max((top + 30.0 + 26.0 * self.series.len() as f64) as u32);
        let mut s = Scene::new(width, height);
        let (x0, x1) = self.x_range;
        let (y0, y1) = self.y_range;
        let px = |x: f64| left + (x - x0) / (x1 - x0) * plot_w;
        let py = |y: f64| top + plot_h - (y - y0) / (y1 - y0) * plot_h;
        s.text(10.0, 24.0, clip(&self.title, (width as f64 - 20.0) as usize / 16), 2, Anchor::Start);
        // Grid and ticks.
        for &t in &self.y_ticks {
            s.line(vec![(left, py(t)), (left + plot_w, py(t))], Rgb::LIGHT, 1.0, false);
            let label = if self.y_percent { format!("{}%", (t * 100.0).round()) } else { fmt_tick(t) };
            s.text(left - 10.0, py(t), label, 2, Anchor::End);
        }
        for &t in &self.x_ticks {
            s.line(vec![(px(t), top), (px(t), top + plot_h)], Rgb::LIGHT, 1.0, false);
            s.text(px(t), top + plot_h + 18.0, fmt_tick(t), 2, Anchor::Middle);
        }
        s.rect(left, top, plot_w, plot_h, None, Some((Rgb::BLACK, 1.5)));
        s.text(left + plot_w / 2.0, top + plot_h + 50.0, &self.x_label, 2, Anchor::Middle);
        s.vtext(28.0, top + plot_h / 2.0, &self.y_label, 2);
        // Lines, clipped to the plot's x range.
        for ser in &self.series {
            let mut run: Vec<(f64, f64)> = Vec::new();
            let mut runs = Vec::new();
            for &(x, y) in &ser.points {
                if y.is_finite() && x >= x0 && x <= x1 {
                    run.push((px(x), py(y.clamp(y0, y1))));
                } else if !run.is_empty() {
                    runs.push(std::mem::take(&mut run));
                }
            }
            runs.push(run);
            for r in runs.into_iter().filter(|r| !r.is_empty()) {
                if self.markers || r.len() == 1 {
                    for &(x, y) in &r {
                        s.circle(x, y, 4.0, ser.color);
                    }
                }
                s.line(r, ser.color, 2.5, ser.dashed);
            }
        }
        // Legend.
        let lx = left + plot_w + 30.0;
        for (i, ser) in self.series.iter().enumerate() {
            let y = top + 12.0 + 26.0 * i as f64;
            s.line(vec![(lx, y), (lx + 44.0, y)], ser.color, 3.0, ser.dashed);
            s.text(lx + 54.0, y, clip(&ser.label, LEGEND_CHARS), 2, Anchor::Start);
        }
        s
    }
}

/// A distinct (colour, dashed) style for the i-th series.
pub fn style(i: usize) -> (Rgb, bool) {
    (super::scene::PALETTE[i % 10], (i / 10) % 2 == 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks() {
        assert_eq!(nice_ticks(0.0, 1.0, 5), vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
        assert_eq!(nice_ticks(1.0, 50.0, 5), vec![10.0, 20.0, 30.0, 40.0, 50.0]);
    }
}
