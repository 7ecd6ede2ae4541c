//! The Python reference scripts, compiled into the binary: an installed `vpr` carries them and
//! never needs the source tree. Each run writes them into a private temporary folder.

use anyhow::{bail, Context, Result};
use std::path::PathBuf;
use std::sync::OnceLock;

const SCRIPTS: &[(&str, &str)] = &[
    ("faiss_kmeans.py", include_str!("../scripts/faiss_kmeans.py")),
    ("numpy_pca.py", include_str!("../scripts/numpy_pca.py")),
    ("faiss_search.py", include_str!("../scripts/faiss_search.py")),
    ("opencv_verify.py", include_str!("../scripts/opencv_verify.py")),
    ("py360_crop.py", include_str!("../scripts/py360_crop.py")),
];

static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();

/// The path of the embedded script `name`, written out on first use.
pub fn path(name: &str) -> Result<PathBuf> {
    let Some((_, text)) = SCRIPTS.iter().find(|(n, _)| *n == name) else { bail!("no embedded script {name}") };
    let dir = match DIR.get() {
        Some(d) => d,
        None => {
            let d = tempfile::Builder::new().prefix("vpr-bench-").tempdir().context("creating a folder for the Python scripts")?;
            let _ = DIR.set(d);
            DIR.get().expect("just set")
        }
    };
    let p = dir.path().join(name);
    if !p.exists() {
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_script_is_embedded_and_written() {
        for (name, text) in super::SCRIPTS {
            let p = super::path(name).unwrap();
            assert_eq!(std::fs::read_to_string(p).unwrap(), *text);
        }
        assert!(super::path("nope.py").is_err());
    }
}
