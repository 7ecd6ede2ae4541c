//! Per-method files for use outside vpr: predictions.csv (query, rank, db image, score,
//! distance, correct), ranking.npy (int64, queries x N, rows of db.txt; -1 pads short lists),
//! scores.npy (float32 inner products), and the descriptors (float32, rows of db.txt /
//! queries.txt; leave-one-out queries are the database rows). All readable with `numpy.load`.

use std::fmt::Write;
use std::path::Path;

use ndarray::Array2;

use vpr_dataset::Dataset;

/// The image lists every method's arrays are indexed by.
pub fn write_lists(dir: &Path, ds: &Dataset) -> std::io::Result<()> {
    let list = |items: &[vpr_dataset::Item]| items.iter().map(|i| i.path.clone()).collect::<Vec<_>>().join("\n") + "\n";
    vpr_data::write_atomic(&dir.join("db.txt"), list(&ds.db).as_bytes())?;
    vpr_data::write_atomic(&dir.join("queries.txt"), list(&ds.queries).as_bytes())
}

/// Write predictions and arrays of one method into `dir`.
pub fn write_method(
    dir: &Path,
    ds: &Dataset,
    ranking: &[Vec<(usize, f32)>],
    positives: &[Vec<usize>],
    descriptors: Option<(&Array2<f32>, Option<&Array2<f32>>)>,
) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut csv = String::from("query,rank,db_image,score,distance,correct\n");
    let q = |s: &str| if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() };
    for (qi, r) in ranking.iter().enumerate() {
        for (k, &(d, s)) in r.iter().enumerate() {
            let dist = match (ds.queries[qi].position, ds.db[d].position) {
                (Some(a), Some(b)) => a.distance(&b).map(|v| format!("{v:.3}")).unwrap_or_default(),
                _ => String::new(),
            };
            let _ = writeln!(
                csv,
                "{},{},{},{s},{dist},{}",
                q(&ds.queries[qi].path),
                k + 1,
                q(&ds.db[d].path),
                u8::from(positives[qi].contains(&d))
            );
        }
    }
    vpr_data::write_atomic_unsynced(&dir.join("predictions.csv"), csv.as_bytes())?;
    let n = ranking.iter().map(Vec::len).max().unwrap_or(0);
    let mut ids = vec![-1i64; ranking.len() * n];
    let mut scores = vec![f32::NAN; ranking.len() * n];
    for (qi, r) in ranking.iter().enumerate() {
        for (k, &(d, s)) in r.iter().enumerate() {
            ids[qi * n + k] = d as i64;
            scores[qi * n + k] = s;
        }
    }
    vpr_data::npy::write(&dir.join("ranking.npy"), &[ranking.len(), n], &ids)?;
    vpr_data::npy::write(&dir.join("scores.npy"), &[ranking.len(), n], &scores)?;
    let write = |name: &str, a: &Array2<f32>| {
        let a = a.as_standard_layout();
        vpr_data::npy::write(&dir.join(name), &[a.nrows(), a.ncols()], a.as_slice().expect("standard layout"))
    };
    // A re-ranked method has no descriptors of its own (they are its first stage's).
    let Some((db_desc, q_desc)) = descriptors else { return Ok(()) };
    write("db_descriptors.npy", db_desc)?;
    // Leave-one-out queries are the database images: their descriptors are db_descriptors.npy.
    match q_desc {
        Some(q) => write("query_descriptors.npy", q),
        None => Ok(()),
    }
}
