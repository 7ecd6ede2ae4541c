//! The on-disk index: a `meta.json` (parsed and checked against the segment files it names,
//! which do not exist), and segment files (header, length, checksum, payload) of every kind the
//! index reads, the item records decoded as a reader does. The first byte picks which.
#![no_main]
use std::path::PathBuf;

fn scratch() -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpr-fuzz-index-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let dir = scratch();
    if mode % 2 == 0 {
        std::fs::write(dir.join(vpr_index::store::META_FILE), rest).unwrap();
        let _ = vpr_index::IndexReader::open(&dir);
        return;
    }
    let path = dir.join("seg-000001.vec");
    std::fs::write(&path, rest).unwrap();
    for kind in [*b"VF32", *b"VF16", *b"ITEM", *b"INDX", vpr_index::features::KIND_FEATURES] {
        if let Ok(f) = vpr_index::segfile::SegFile::open(&path, kind) {
            let _ = f.f32s();
            let _ = f.u16s();
            let _ = serde_json::from_slice::<Vec<vpr_index::Place>>(f.payload());
        }
    }
});
