//! Turning command-line paths into a list of image files, and writing per-image results.

use anyhow::{Context, Result};
use std::path::{Path, PathBuf};

const IMAGE_EXTENSIONS: [&str; 5] = ["jpg", "jpeg", "png", "webp", "jfif"];

fn is_image_name(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

/// Expand directories (recursively, sorted, image extensions only); files are taken as given so a
/// wrong file still gets its own clear error later.
pub fn collect_images(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut stack = vec![p.clone()];
            let mut found = Vec::new();
            while let Some(d) = stack.pop() {
                for e in std::fs::read_dir(&d)? {
                    let path = e?.path();
                    if path.is_dir() {
                        stack.push(path);
                    } else if is_image_name(&path) {
                        found.push(path);
                    }
                }
            }
            found.sort();
            out.extend(found);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// True for a `.txt` path: a list of image paths, one per line.
pub fn is_image_list(p: &Path) -> bool {
    p.extension().is_some_and(|e| e == "txt")
}

/// The entries of an image list (blank lines and `#` comments skipped), each as the file
/// (relative entries resolved against the list's folder) and the entry as written.
pub fn read_image_list(list: &Path) -> Result<Vec<(PathBuf, String)>> {
    let text = std::fs::read_to_string(list).with_context(|| format!("{}: cannot read", list.display()))?;
    let base = list.parent().unwrap_or(Path::new("."));
    Ok(text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).map(|l| (base.join(l), l.to_string())).collect())
}

/// Output file names, one per input: the file stem, made unique with the parent folder name (and a
/// counter) when two inputs share a stem.
pub fn unique_stems(paths: &[PathBuf]) -> Vec<String> {
    let stem = |p: &Path| p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "image".into());
    let mut seen = std::collections::HashMap::<String, usize>::new();
    for p in paths {
        *seen.entry(stem(p)).or_default() += 1;
    }
    let mut used = std::collections::HashSet::new();
    paths
        .iter()
        .map(|p| {
            let s = stem(p);
            let mut name = if seen[&s] > 1 {
                let parent = p.parent().and_then(|d| d.file_name()).map(|d| d.to_string_lossy().into_owned());
                parent.map_or(s.clone(), |d| format!("{d}__{s}"))
            } else {
                s
            };
            let base = name.clone();
            let mut i = 1;
            while !used.insert(name.clone()) {
                i += 1;
                name = format!("{base}_{i}");
            }
            name
        })
        .collect()
}

/// Progress of a stage: a bar on a terminal, log lines elsewhere.
pub fn progress(len: usize, what: &str) -> crate::progress::Progress {
    crate::progress::Progress::new(len, what)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stems_are_unique() {
        let p = |s: &str| PathBuf::from(s);
        let names = unique_stems(&[p("a/x.jpg"), p("b/x.jpg"), p("c/y.png"), p("a/x.png")]);
        assert_eq!(names, vec!["a__x", "b__x", "y", "a__x_2"]);
    }
}
