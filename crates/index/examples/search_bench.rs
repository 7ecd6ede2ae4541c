//! Runs the search benchmark from the command line until the `vpr bench search` CLI wires it:
//! `cargo run --release -p vpr-index --example search_bench -- [N:D ...]`.

fn main() -> anyhow::Result<()> {
    let mut cfg = vpr_index::bench::BenchConfig::default();
    let sizes: Vec<(usize, usize)> = std::env::args()
        .skip(1)
        .map(|a| {
            let (n, d) = a.split_once(':').ok_or_else(|| anyhow::anyhow!("expected N:D, got {a}"))?;
            Ok((n.parse()?, d.parse()?))
        })
        .collect::<anyhow::Result<_>>()?;
    if !sizes.is_empty() {
        cfg.sizes = sizes;
    }
    let t = std::time::Instant::now();
    let report = vpr_index::bench::run_search_bench(&cfg)?;
    print!("{}", vpr_index::bench::format_table(&report, cfg.queries));
    println!("total {:.0}s", t.elapsed().as_secs_f64());
    Ok(())
}
