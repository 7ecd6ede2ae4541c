//! Every dataset importer on bytes from disk: the first byte picks the layout, the rest is split
//! at NUL bytes into that layout's files (manifest.json; gt.csv; a database.csv alone, the
//! leave-one-out set; database.csv + queries.csv; Daejeon520's database.csv + query.csv beside an
//! annotations folder; a Patch-NetVLAD .npz).
#![no_main]
use std::path::PathBuf;

fn scratch() -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpr-fuzz-dataset-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let dir = scratch();
    let mut parts = rest.split(|&b| b == 0);
    let mut put = |name: &str| {
        let bytes = parts.next().unwrap_or(&[]);
        std::fs::write(dir.join(name), bytes).unwrap();
    };
    let target = match mode % 6 {
        0 => {
            put("manifest.json");
            dir.clone()
        }
        1 => {
            put("gt.csv");
            dir.clone()
        }
        2 => {
            put("database.csv");
            dir.clone()
        }
        3 => {
            put("database.csv");
            put("queries.csv");
            dir.clone()
        }
        4 => {
            put("database.csv");
            put("query.csv");
            std::fs::create_dir_all(dir.join("annotations")).unwrap();
            put("annotations/query_00001.csv");
            dir.clone()
        }
        _ => {
            put("gt.npz");
            dir.join("gt.npz")
        }
    };
    let _ = vpr_dataset::import(&target, None);
});
