//! The figures of a report: per backbone, Recall@N, Precision@N and recall-against-D curves of
//! all methods; per method, the outcome map of the queries and a qualitative grid.

use std::path::Path;

use super::{MethodReport, RunReport};
use vpr_dataset::Dataset;
use vpr_plot::chart::{nice_ticks, style, LineChart, Series};
use super::grid::{self, Row};
use super::outcome_map::{self, Spot};

/// Recall@N, Precision@N and recall-vs-D charts for one backbone; returns the file stems written
/// (relative to `dir`).
pub fn backbone_charts(dir: &Path, r: &RunReport, backbone: &str) -> std::io::Result<Vec<String>> {
    let ms: Vec<&MethodReport> = r.methods.iter().filter(|m| m.backbone == backbone).collect();
    if ms.is_empty() {
        return Ok(vec![]);
    }
    let mut out = Vec::new();
    // Beyond the database size every curve is flat: stop there.
    let max_n = ms[0].scores.main.recall.len().min(r.input.db_used).max(2) as f64;
    let curve = |f: &dyn Fn(&MethodReport) -> Vec<f64>| -> Vec<Series> {
        ms.iter()
            .enumerate()
            .map(|(i, m)| {
                let (color, dashed) = style(i);
                let points = f(m).iter().enumerate().map(|(k, v)| ((k + 1) as f64, *v)).collect();
                Series { label: m.label.clone(), color, dashed, points }
            })
            .collect()
    };
    let base = |title: String, y_label: &str, series: Vec<Series>| LineChart {
        title,
        x_label: "N (number of retrieved images)".into(),
        y_label: y_label.into(),
        x_range: (1.0, max_n),
        y_range: (0.0, 1.0),
        x_ticks: std::iter::once(1.0).chain(nice_ticks(0.0, max_n, 5).into_iter().filter(|t| *t > 1.0)).collect(),
        y_ticks: nice_ticks(0.0, 1.0, 5),
        y_percent: true,
        series,
        markers: false,
    };
    let truth = ms[0].scores.main.short();
    let stem = format!("figures/recall_at_n_{backbone}");
    base(format!("{}: Recall@N, {backbone}, {truth}", r.dataset), "Recall@N", curve(&|m| m.scores.main.recall.clone()))
        .render()
        .save(&dir.join(&stem))?;
    out.push(stem);
    let stem = format!("figures/precision_at_n_{backbone}");
    base(format!("{}: Precision@N, {backbone}, {truth}", r.dataset), "Precision@N", curve(&|m| m.scores.main.precision.clone()))
        .render()
        .save(&dir.join(&stem))?;
    out.push(stem);
    // Recall against D (the swept thresholds).
    let ds: Vec<f64> = ms[0].scores.sweep.iter().filter_map(|e| e.threshold).collect();
    if !ds.is_empty() {
        let series = ms
            .iter()
            .enumerate()
            .map(|(i, m)| {
                let (color, dashed) = style(i);
                let points = m.scores.sweep.iter().filter_map(|e| Some((e.threshold?, e.recall_at(1)))).collect();
                Series { label: m.label.clone(), color, dashed, points }
            })
            .collect();
        let (lo, hi) = (ds.iter().copied().fold(f64::MAX, f64::min), ds.iter().copied().fold(f64::MIN, f64::max));
        let pad = ((hi - lo) * 0.03).max(0.5);
        let chart = LineChart {
            title: format!("{}: Recall@1 against D, {backbone}", r.dataset),
            x_label: format!("D (positive distance threshold, {})", r.unit),
            y_label: "Recall@1".into(),
            x_range: (lo - pad, hi + pad),
            y_range: (0.0, 1.0),
            x_ticks: ds.clone(),
            y_ticks: nice_ticks(0.0, 1.0, 5),
            y_percent: true,
            series,
            markers: true,
        };
        let stem = format!("figures/recall_vs_d_{backbone}");
        chart.render().save(&dir.join(&stem))?;
        out.push(stem);
    }
    Ok(out)
}

/// Where each item is drawn: local metres for geographic positions, frame numbers otherwise.
fn places(ds: &Dataset) -> (Vec<Option<Spot>>, Vec<Option<Spot>>) {
    let ll: Vec<Option<(f64, f64)>> =
        ds.queries.iter().chain(&ds.db).map(|i| i.position.and_then(|p| p.to_latlon().ok())).collect();
    let known: Vec<(f64, f64)> = ll.iter().flatten().copied().collect();
    let place = |i: usize, it: &vpr_dataset::Item| -> Option<Spot> {
        match it.position? {
            vpr_geo::Position::Frame(f) => Some(Spot::Frame(f)),
            _ => {
                let (lat, lon) = ll[i]?;
                let n = known.len() as f64;
                let (lat0, lon0) = known.iter().fold((0.0, 0.0), |a, p| (a.0 + p.0 / n, a.1 + p.1 / n));
                // Equirectangular around the mean: fine over a city.
                Some(Spot::Metres((lon - lon0) * lat0.to_radians().cos() * 111_320.0, (lat - lat0) * 110_574.0))
            }
        }
    };
    // Without any query position, the query's index stands in for its frame number.
    let none = ds.queries.iter().all(|q| q.position.is_none());
    let q = ds.queries.iter().enumerate().map(|(i, it)| if none { Some(Spot::Frame(i as i64)) } else { place(i, it) }).collect();
    let d = ds.db.iter().enumerate().map(|(i, it)| place(ds.queries.len() + i, it)).collect();
    (q, d)
}

/// The outcome map and the qualitative grid of one method; `root` resolves dataset paths,
/// `grid_queries` are the (subset) query indices shown in every method's grid.
pub fn method_figures(
    dir: &Path,
    r: &RunReport,
    ds: &Dataset,
    root: &Path,
    m: &MethodReport,
    ranking: &[Vec<(usize, f32)>],
    grid_queries: &[usize],
) -> std::io::Result<Vec<String>> {
    let mut out = Vec::new();
    let name = format!("{}__{}", m.backbone, super::slug(&m.label));
    let (qp, dp) = places(ds);
    let queries: Vec<(Spot, usize)> =
        qp.iter().zip(&m.scores.classes).filter_map(|(p, &c)| Some(((*p)?, c))).collect();
    if !queries.is_empty() {
        let db: Vec<Spot> = dp.into_iter().flatten().collect();
        let title = format!("{}: queries by outcome, {} {}", r.dataset, m.backbone, m.label);
        let stem = format!("figures/map_{name}");
        outcome_map::render(&title, &queries, &db).save(&dir.join(&stem))?;
        out.push(stem);
    }
    let rows: Vec<Row> = grid_queries
        .iter()
        .map(|&q| Row {
            query: root.join(&ds.queries[q].path),
            query_label: format!("q{q}"),
            results: ranking[q]
                .iter()
                .take(4)
                .map(|&(d, s)| (root.join(&ds.db[d].path), m.scores.positives[q].contains(&d), s))
                .collect(),
        })
        .collect();
    if !rows.is_empty() {
        let title = format!("{} {}: query | top-4 (green correct, red wrong)", m.backbone, m.label);
        let stem = format!("figures/grid_{name}");
        grid::render(&title, &rows).save(&dir.join(&stem))?;
        out.push(stem);
    }
    Ok(out)
}

/// Up to `n` queries with a positive, spread evenly over the query list (the same for every
/// method, so grids can be compared row by row); the seed shifts the start.
pub fn pick_grid_queries(has_positive: &[bool], n: usize, seed: u64) -> Vec<usize> {
    let cand: Vec<usize> = (0..has_positive.len()).filter(|&i| has_positive[i]).collect();
    if cand.len() <= n {
        return cand;
    }
    let step = cand.len() as f64 / n as f64;
    let offset = (seed % 1000) as f64 / 1000.0 * step;
    (0..n).map(|k| cand[((offset + k as f64 * step) as usize).min(cand.len() - 1)]).collect()
}
