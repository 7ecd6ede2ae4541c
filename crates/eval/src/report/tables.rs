//! report.csv (every number, one per row) and report.md (the tables a paper would print).

use std::fmt::Write;
use std::path::Path;

use super::{Entry, MethodReport, RunReport, COUNTING, PRECISION_DEFINITION};

fn num(v: f64) -> String {
    if v.is_finite() {
        format!("{v}")
    } else {
        String::new()
    }
}

/// Text for a Markdown table cell: `|` would end the cell.
fn cell(s: &str) -> String {
    s.replace('|', "\\|")
}

fn pct(v: f64) -> String {
    if v.is_finite() {
        format!("{:.1}", 100.0 * v)
    } else {
        "n/a".into()
    }
}

/// Long format: `backbone,pipeline,label,ground_truth,threshold,unit,metric,n,value`.
pub fn csv(r: &RunReport) -> String {
    let mut o = String::from("backbone,pipeline,label,ground_truth,threshold,unit,metric,n,value\n");
    let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
    let mut row = |m: &MethodReport, e: Option<&Entry>, metric: &str, n: &str, v: String| {
        let (truth, d, unit) = match e {
            Some(e) => (e.truth.clone(), e.threshold.map(num).unwrap_or_default(), e.unit.clone().unwrap_or_default()),
            None => (String::new(), String::new(), String::new()),
        };
        let _ = writeln!(o, "{},{},{},{truth},{d},{unit},{metric},{n},{v}", m.backbone, q(&m.pipeline), q(&m.label));
    };
    for m in &r.methods {
        for e in &m.scores.sweep {
            row(m, Some(e), "evaluated", "", e.evaluated.to_string());
            row(m, Some(e), "without_positives", "", e.without_positives.to_string());
            for (i, v) in e.recall.iter().enumerate() {
                row(m, Some(e), "recall", &(i + 1).to_string(), num(*v));
            }
            for (i, v) in e.precision.iter().enumerate() {
                row(m, Some(e), "precision", &(i + 1).to_string(), num(*v));
            }
            let o = e.outcomes;
            for (k, v) in [("rank1", o.rank1), ("rank2_5", o.rank2_5), ("rank6_10", o.rank6_10), ("rank11_20", o.rank11_20), ("not_within_20", o.not_within_20)] {
                row(m, Some(e), &format!("outcome_{k}"), "", v.to_string());
            }
        }
        row(m, None, "descriptor_dim", "", m.descriptor_dim.to_string());
        row(m, None, "median_top1_error", "", m.scores.median_top1_error.map(num).unwrap_or_default());
        row(m, None, "top1_error_count", "", m.scores.top1_error_count.to_string());
        if let Some(p) = &m.scores.position {
            for (name, s) in [("top1", &p.top1), ("estimate", &p.estimate)] {
                if let Some(s) = s {
                    for (k, v) in [("median_m", s.median_m), ("p90_m", s.p90_m), ("mean_m", s.mean_m), ("within_10m", s.within_10m), ("within_25m", s.within_25m), ("within_50m", s.within_50m)] {
                        row(m, None, &format!("{name}_error_{k}"), "", num(v));
                    }
                    row(m, None, &format!("{name}_error_count"), "", s.count.to_string());
                }
            }
        }
        row(m, None, "train_seconds", "", num(m.train_seconds));
        row(m, None, "describe_seconds", "", num(m.describe_seconds));
        row(m, None, "search_seconds", "", num(m.search_seconds));
    }
    o
}

fn backbones(r: &RunReport) -> Vec<String> {
    let mut b: Vec<String> = Vec::new();
    for m in &r.methods {
        if !b.contains(&m.backbone) {
            b.push(m.backbone.clone());
        }
    }
    b
}

/// The markdown report.
pub fn markdown(r: &RunReport) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "# vpr eval: {}\n", r.dataset);
    let _ = writeln!(o, "Dataset `{}` (format {}), seed {}.\n", r.dataset_path, r.format, r.seed);
    let i = &r.input;
    let _ = writeln!(
        o,
        "Database: {} listed, {} used. Queries: {} listed, {} used. Main ground truth: {}.\n",
        i.db_listed, i.db_used, i.queries_listed, i.queries_used, r.main_truth
    );
    if !i.excluded_db.is_empty() || !i.excluded_queries.is_empty() {
        let _ = writeln!(o, "## Excluded inputs\n");
        let _ = writeln!(o, "| set | path | reason |\n|---|---|---|");
        for (set, list) in [("database", &i.excluded_db), ("query", &i.excluded_queries)] {
            for e in list {
                let detail = match &e.reason {
                    vpr_dataset::subset::Reason::Unreadable(m) => format!("unreadable: {}", m.replace('|', "/")),
                    other => other.key().to_string(),
                };
                let _ = writeln!(o, "| {set} | `{}` | {detail} |", e.path);
            }
        }
        let _ = writeln!(o, "\nCounts: database {:?}, queries {:?}.\n", i.excluded_db_counts, i.excluded_query_counts);
    }
    let _ = writeln!(o, "## How queries are counted\n");
    for c in COUNTING {
        let _ = writeln!(o, "- {c}");
    }
    let _ = writeln!(o, "- {PRECISION_DEFINITION}\n");
    if let Some(m) = r.methods.first() {
        let e = &m.scores.main;
        let _ = writeln!(o, "At the main ground truth: {} queries evaluated, {} without positives.\n", e.evaluated, e.without_positives);
    }
    for b in backbones(r) {
        let ms: Vec<&MethodReport> = r.methods.iter().filter(|m| m.backbone == b).collect();
        let _ = writeln!(o, "## {b}: Recall@N and Precision@N (%), {}\n", r.main_truth);
        let _ = writeln!(o, "| method | dim | bytes | R@1 | R@5 | R@10 | R@20 | P@1 | P@5 | P@10 | P@20 | median top-1 error ({}) |", r.unit);
        let _ = writeln!(o, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
        for m in &ms {
            let e = &m.scores.main;
            let _ = writeln!(
                o,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                cell(&m.label),
                m.descriptor_dim,
                m.descriptor_dim * 4,
                pct(e.recall_at(1)),
                pct(e.recall_at(5)),
                pct(e.recall_at(10)),
                pct(e.recall_at(20)),
                pct(e.precision_at(1)),
                pct(e.precision_at(5)),
                pct(e.precision_at(10)),
                pct(e.precision_at(20)),
                m.scores.median_top1_error.map_or("n/a".into(), |v| format!("{v:.1}"))
            );
        }
        let _ = writeln!(o, "\nOutcome: rank of the first correct result (queries).\n");
        let _ = writeln!(o, "| method | 1 | 2-5 | 6-10 | 11-20 | not within 20 |\n|---|---:|---:|---:|---:|---:|");
        for m in &ms {
            let x = m.scores.main.outcomes;
            let _ = writeln!(o, "| {} | {} | {} | {} | {} | {} |", cell(&m.label), x.rank1, x.rank2_5, x.rank6_10, x.rank11_20, x.not_within_20);
        }
        let sweep: Vec<&Entry> = ms.first().map(|m| m.scores.sweep.iter().filter(|e| e.threshold.is_some()).collect()).unwrap_or_default();
        if !sweep.is_empty() {
            let _ = writeln!(o, "\nRecall@1 / Recall@5 (%) against D ({}, from positions).\n", r.unit);
            let head: Vec<String> = sweep.iter().map(|e| format!("D={}", e.threshold.unwrap())).collect();
            let _ = writeln!(o, "| method | {} |\n|---|{}", head.join(" | "), "---:|".repeat(head.len()));
            for m in &ms {
                let cells: Vec<String> = m
                    .scores
                    .sweep
                    .iter()
                    .filter(|e| e.threshold.is_some())
                    .map(|e| format!("{} / {}", pct(e.recall_at(1)), pct(e.recall_at(5))))
                    .collect();
                let _ = writeln!(o, "| {} | {} |", cell(&m.label), cells.join(" | "));
            }
        }
        if ms.iter().any(|m| m.scores.position.is_some()) {
            let _ = writeln!(o, "\nPosition error (m): top-1 image vs. estimate from the top-20 (vpr_geo::estimate_position).\n");
            let _ = writeln!(o, "| method | top-1 median | top-1 p90 | top-1 <=25 m | estimate median | estimate p90 | est. <=10 m | est. <=25 m | est. <=50 m |");
            let _ = writeln!(o, "|---|---:|---:|---:|---:|---:|---:|---:|---:|");
            let f = |v: Option<f64>| v.map_or("n/a".into(), |v| format!("{v:.1}"));
            for m in &ms {
                let Some(p) = &m.scores.position else { continue };
                let t = p.top1.as_ref();
                let e = p.estimate.as_ref();
                let _ = writeln!(
                    o,
                    "| {} | {} | {} | {} | {} | {} | {} | {} | {} |",
                    cell(&m.label),
                    f(t.map(|s| s.median_m)),
                    f(t.map(|s| s.p90_m)),
                    t.map_or("n/a".into(), |s| pct(s.within_25m)),
                    f(e.map(|s| s.median_m)),
                    f(e.map(|s| s.p90_m)),
                    e.map_or("n/a".into(), |s| pct(s.within_10m)),
                    e.map_or("n/a".into(), |s| pct(s.within_25m)),
                    e.map_or("n/a".into(), |s| pct(s.within_50m)),
                );
            }
        }
        if ms.iter().any(|m| m.scores.position.as_ref().is_some_and(|p| p.truth_inside_radius.is_some())) {
            let _ = writeln!(o, "\nCalibration of the estimate: how often the true position lies inside the reported radius, and accuracy (share within 25 m) by confidence.\n");
            let _ = writeln!(o, "| method | truth inside radius | median radius (m) | conf <0.3 | 0.3-0.6 | 0.6-0.9 | >=0.9 |\n|---|---:|---:|---:|---:|---:|---:|");
            for m in &ms {
                let Some(p) = &m.scores.position else { continue };
                let bands: Vec<String> = p.by_confidence.iter().map(|b| if b.count == 0 { "-".into() } else { format!("{} ({})", pct(b.within_25m), b.count) }).collect();
                let _ = writeln!(
                    o,
                    "| {} | {} | {} | {} |",
                    cell(&m.label),
                    p.truth_inside_radius.map_or("n/a".into(), pct),
                    p.median_radius_m.map_or("n/a".into(), |v| format!("{v:.1}")),
                    bands.join(" | ")
                );
            }
        }
        let _ = writeln!(o);
    }
    let _ = writeln!(o, "## Methods\n\nPer-stage cost per query: pooling (local PCA, pooling, reduction) = describe time / images described; search = search time / queries.\n\n| backbone | label | pipeline | dim | train s | describe s | search s | pool ms/image | search ms/query | notes |\n|---|---|---|---:|---:|---:|---:|---:|---:|---|");
    let n_desc = (r.input.db_used + if r.input.queries_used == r.input.db_used { 0 } else { r.input.queries_used }).max(1) as f64;
    let n_q = r.input.queries_used.max(1) as f64;
    for m in &r.methods {
        let _ = writeln!(
            o,
            "| {} | {} | `{}` | {} | {:.1} | {:.1} | {:.2} | {:.2} | {:.2} | {} |",
            m.backbone,
            cell(&m.label),
            m.pipeline.replace('|', "\\|"),
            m.descriptor_dim,
            m.train_seconds,
            m.describe_seconds,
            m.search_seconds,
            1e3 * m.describe_seconds / n_desc,
            1e3 * m.search_seconds / n_q,
            cell(&m.notes.join("; "))
        );
    }
    for f in &r.failed_methods {
        let _ = writeln!(o, "| {} | FAILED | `{}` | | | | | | | {} |", f.backbone, f.pipeline.replace('|', "\\|"), f.error.replace('|', "/"));
    }
    let _ = writeln!(o, "\n## Local features\n\n| backbone | mode | top-K | max side | upscale to | images | extracted | from cache | failed | features/image | seconds | ms/image extracted |\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for x in &r.extraction {
        let _ = writeln!(
            o,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {:.1} | {:.1} | {} |",
            x.backbone,
            x.mode,
            x.top_k.map_or("all".into(), |k| k.to_string()),
            x.max_side,
            x.upscale_to.map_or("-".into(), |k| k.to_string()),
            x.images,
            x.extracted,
            x.from_cache,
            x.failed,
            x.mean_features_per_image,
            x.seconds,
            if x.extracted > 0 { format!("{:.0}", 1e3 * x.seconds / x.extracted as f64) } else { "(cached)".into() }
        );
    }
    if !r.notes.is_empty() {
        let _ = writeln!(o, "\n## Notes\n");
        for n in &r.notes {
            let _ = writeln!(o, "- {n}");
        }
    }
    if !r.figures.is_empty() {
        let _ = writeln!(o, "\n## Figures\n");
        for f in r.figures.iter().filter(|f| f.ends_with(".png")) {
            let _ = writeln!(o, "- [{f}]({f}) (and .svg)");
        }
    }
    o
}

/// Write report.csv and report.md (atomically).
pub fn write(dir: &Path, r: &RunReport) -> std::io::Result<()> {
    vpr_data::write_atomic(&dir.join("report.csv"), csv(r).as_bytes())?;
    vpr_data::write_atomic(&dir.join("report.md"), markdown(r).as_bytes())
}
