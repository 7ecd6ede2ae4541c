//! The queries coloured by outcome — the SPVP paper's "heatmap" figure. Geographic datasets:
//! a map (east/north metres around the mean position) with the database as grey dots. Frame-index
//! datasets: frame number against outcome class, one mark per query.

use vpr_plot::scene::{clip, Anchor, Rgb, Scene};

/// Outcome classes by the rank of the first correct result, plus queries without positives.
pub const CLASSES: [&str; 6] = ["top-1", "2-5", "6-10", "11-20", "not in top 20", "no positive"];
const SHORT: [&str; 6] = ["1", "2-5", "6-10", "11-20", ">20", "none"];
pub const COLORS: [Rgb; 6] =
    [Rgb(30, 160, 60), Rgb(150, 200, 40), Rgb(240, 190, 20), Rgb(245, 120, 20), Rgb(215, 40, 40), Rgb(170, 170, 170)];

/// Class of a query whose first correct result is at `rank` (1-based); `None` = not retrieved.
pub fn class_of(first_correct: Option<usize>, has_positive: bool) -> usize {
    if !has_positive {
        return 5;
    }
    match first_correct {
        Some(1) => 0,
        Some(2..=5) => 1,
        Some(6..=10) => 2,
        Some(11..=20) => 3,
        _ => 4,
    }
}

/// Where a query (or database image) is drawn.
#[derive(Debug, Clone, Copy)]
pub enum Spot {
    /// Local metres east / north.
    Metres(f64, f64),
    Frame(i64),
}

fn legend(s: &mut Scene, x: f64, y: f64, counts: &[usize; 6]) {
    let evaluated: usize = counts[..5].iter().sum();
    for (i, name) in CLASSES.iter().enumerate() {
        let yy = y + 28.0 * i as f64;
        s.circle(x + 8.0, yy, 7.0, COLORS[i]);
        let share = if i < 5 && evaluated > 0 { format!(" {:.1}%", 100.0 * counts[i] as f64 / evaluated as f64) } else { String::new() };
        s.text(x + 24.0, yy, format!("{name}: {}{share}", counts[i]), 2, Anchor::Start);
    }
}

/// Draw the figure. `queries[i]` = (place, class), `db` = database places (maps only).
pub fn render(title: &str, queries: &[(Spot, usize)], db: &[Spot]) -> Scene {
    let (left, top, pw, ph) = (90.0, 60.0, 640.0, 480.0);
    let mut s = Scene::new(1180, 620);
    s.text(10.0, 24.0, clip(title, (s.width as usize - 20) / 16), 2, Anchor::Start);
    let mut counts = [0usize; 6];
    for &(_, c) in queries {
        counts[c] += 1;
    }
    let metres: Vec<(f64, f64)> = queries
        .iter()
        .map(|q| q.0)
        .chain(db.iter().copied())
        .filter_map(|p| if let Spot::Metres(e, n) = p { Some((e, n)) } else { None })
        .collect();
    s.rect(left, top, pw, ph, None, Some((Rgb::BLACK, 1.5)));
    if !metres.is_empty() {
        // Equal scale on both axes, so the map is not distorted.
        let (mut xa, mut xb, mut ya, mut yb) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(e, n) in &metres {
            (xa, xb, ya, yb) = (xa.min(e), xb.max(e), ya.min(n), yb.max(n));
        }
        let span = (xb - xa).max(yb - ya).max(1.0) * 1.08;
        let scale = (pw / span).min(ph / span);
        let (cx, cy) = ((xa + xb) / 2.0, (ya + yb) / 2.0);
        let at = |e: f64, n: f64| (left + pw / 2.0 + (e - cx) * scale, top + ph / 2.0 - (n - cy) * scale);
        for p in db {
            if let Spot::Metres(e, n) = p {
                let (x, y) = at(*e, *n);
                s.circle(x, y, 1.5, Rgb(200, 200, 200));
            }
        }
        // Failures last, so they are not hidden under successes.
        let mut order: Vec<&(Spot, usize)> = queries.iter().collect();
        order.sort_by_key(|q| q.1);
        for q in order {
            if let Spot::Metres(e, n) = q.0 {
                let (x, y) = at(e, n);
                s.circle(x, y, 4.0, COLORS[q.1]);
            }
        }
        // Scale bar.
        // The largest 1, 2 or 5 x 10^k metres not above a quarter of the span.
        let quarter = span / 4.0;
        let p = 10f64.powf(quarter.log10().floor());
        let bar_m = [5.0, 2.0, 1.0].iter().map(|m| m * p).find(|b| *b <= quarter).unwrap_or(p);
        let (bx, by) = (left + 20.0, top + ph - 20.0);
        s.line(vec![(bx, by), (bx + bar_m * scale, by)], Rgb::BLACK, 3.0, false);
        s.text(bx, by - 16.0, format!("{bar_m} m"), 2, Anchor::Start);
        s.text(left + pw / 2.0, top + ph + 30.0, "east (m)  -  grey: database", 2, Anchor::Middle);
        s.vtext(40.0, top + ph / 2.0, "north (m)", 2);
    } else {
        let frames: Vec<i64> = queries.iter().filter_map(|q| if let Spot::Frame(f) = q.0 { Some(f) } else { None }).collect();
        let (fa, fb) = (frames.iter().copied().min().unwrap_or(0), frames.iter().copied().max().unwrap_or(1));
        let fb = if fb == fa { fa + 1 } else { fb };
        let px = |f: i64| left + 10.0 + (f - fa) as f64 / (fb - fa) as f64 * (pw - 20.0);
        let row_h = ph / 6.0;
        for i in 0..CLASSES.len() {
            let y = top + row_h * (i as f64 + 0.5);
            s.line(vec![(left, y), (left + pw, y)], Rgb::LIGHT, 1.0, false);
            s.text(left - 8.0, y, SHORT[i], 2, Anchor::End);
        }
        for &(p, c) in queries {
            if let Spot::Frame(f) = p {
                let (x, y) = (px(f), top + row_h * (c as f64 + 0.5));
                s.rect(x - 1.0, y - row_h * 0.35, 2.0, row_h * 0.7, Some(COLORS[c]), None);
            }
        }
        for t in vpr_plot::chart::nice_ticks(fa as f64, fb as f64, 6) {
            s.text(px(t as i64), top + ph + 18.0, format!("{}", t as i64), 2, Anchor::Middle);
        }
        s.text(left + pw / 2.0, top + ph + 48.0, "query frame index", 2, Anchor::Middle);
    }
    legend(&mut s, left + pw + 40.0, top + 20.0, &counts);
    s
}
