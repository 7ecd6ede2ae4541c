//! On-disk cache of local features, so that trying other pooling settings on the same images
//! never runs the CNN again.
//!
//! One entry per (extraction settings, image file): the key is the sha256 of the backbone name,
//! the sha256 of its weights, the extraction settings, and the image's absolute path, size and
//! modification time — editing or replacing an image, or changing the weights, misses the cache.
//! An entry is an `.npz` (`vpr_data::features`: numpy-readable), or, for
//! an image that failed, an `.err` file with the message (so a second run neither retries a
//! corrupt file nor needs the network for it). Entries are written atomically; a damaged entry
//! reads as a miss and is recomputed.

use std::path::{Path, PathBuf};

use serde::Serialize;
use sha2::{Digest, Sha256};
use vpr_core::LocalFeatures;

use crate::features::from_npz_bytes;

/// Cache entry format; bump when the layout or the meaning of an entry changes.
const VERSION: u32 = 2;

/// The extraction settings an entry depends on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ExtractKey {
    pub backbone: String,
    pub weights_sha256: String,
    /// "dense" or "sparse".
    pub mode: String,
    pub max_side: u32,
    /// Images whose longer side is below this are scaled up to it first (None: never).
    pub upscale_to: Option<u32>,
    /// Features kept per image (None: all), always raw (unnormalised) activations.
    pub top_k: Option<usize>,
}

/// A cached result for one image.
#[derive(Debug, Clone)]
pub enum Entry {
    Features(LocalFeatures),
    Failed(String),
}

/// The cache of one extraction setting.
#[derive(Debug, Clone)]
pub struct FeatureCache {
    dir: PathBuf,
    tag: String,
}

impl FeatureCache {
    /// Entries live under `root/<backbone>/`.
    pub fn new(root: &Path, key: &ExtractKey) -> Self {
        let tag = serde_json::to_string(&(VERSION, key)).expect("plain struct serialises");
        Self { dir: root.join(&key.backbone), tag }
    }

    /// The key of `image` (stats the file; an error if it cannot be read).
    pub fn key(&self, image: &Path) -> std::io::Result<String> {
        let abs = std::fs::canonicalize(image)?;
        let meta = std::fs::metadata(&abs)?;
        let mtime = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos());
        let mut h = Sha256::new();
        h.update(self.tag.as_bytes());
        h.update([0]);
        h.update(abs.to_string_lossy().as_bytes());
        h.update([0]);
        h.update(meta.len().to_le_bytes());
        h.update(mtime.to_le_bytes());
        Ok(h.finalize().iter().take(16).map(|b| format!("{b:02x}")).collect())
    }

    fn path(&self, key: &str, ext: &str) -> PathBuf {
        self.dir.join(&key[..2]).join(format!("{key}.{ext}"))
    }

    /// Whether an entry (features or a failure) exists for `key`, without reading it.
    pub fn contains(&self, key: &str) -> bool {
        self.path(key, "npz").is_file() || self.path(key, "err").is_file()
    }

    /// The cached failure of `key`, if the image failed (without reading any features).
    pub fn load_failure(&self, key: &str) -> Option<Entry> {
        std::fs::read_to_string(self.path(key, "err")).ok().map(Entry::Failed)
    }

    /// The cached entry, or `None` on a miss (including an unreadable entry).
    pub fn load(&self, key: &str) -> Option<Entry> {
        if let Ok(msg) = std::fs::read_to_string(self.path(key, "err")) {
            return Some(Entry::Failed(msg));
        }
        let bytes = std::fs::read(self.path(key, "npz")).ok()?;
        from_npz_bytes(&bytes).map(Entry::Features)
    }

    /// Store features (atomically).
    pub fn store(&self, key: &str, f: &LocalFeatures) -> std::io::Result<()> {
        let path = self.path(key, "npz");
        std::fs::create_dir_all(path.parent().expect("entry has a folder"))?;
        crate::features::write(&path, f)
    }

    /// Remember that an image failed, with the message.
    pub fn store_failure(&self, key: &str, msg: &str) -> std::io::Result<()> {
        let path = self.path(key, "err");
        std::fs::create_dir_all(path.parent().expect("entry has a folder"))?;
        crate::write_atomic_unsynced(&path, msg.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    #[test]
    fn round_trip_and_keys() {
        let d = tempfile::tempdir().unwrap();
        let img = d.path().join("a.jpg");
        std::fs::write(&img, b"x").unwrap();
        let key = ExtractKey {
            backbone: "effnet-lite0".into(),
            weights_sha256: "abc".into(),
            mode: "dense".into(),
            max_side: 640,
            upscale_to: None,
            top_k: None,
        };
        let c = FeatureCache::new(&d.path().join("cache"), &key);
        let k = c.key(&img).unwrap();
        assert!(c.load(&k).is_none());
        let f = LocalFeatures {
            desc: Array2::from_shape_fn((3, 4), |(i, j)| (i * 4 + j) as f32),
            xy: Array2::from_shape_fn((3, 2), |(i, j)| (i + j) as f32),
            scale: vec![16.0; 3],
            score: vec![3.0, 2.0, 1.0],
            image_size: (64, 32),
        };
        c.store(&k, &f).unwrap();
        let Some(Entry::Features(g)) = c.load(&k) else { panic!("miss") };
        assert_eq!((g.desc, g.xy, g.scale, g.score, g.image_size), (f.desc, f.xy, f.scale, f.score, f.image_size));
        // Other settings, or a changed file, give another key.
        let other = FeatureCache::new(&d.path().join("cache"), &ExtractKey { max_side: 320, ..key });
        assert_ne!(other.key(&img).unwrap(), k);
        std::fs::write(&img, b"xy").unwrap();
        assert_ne!(c.key(&img).unwrap(), k);
        c.store_failure("ffee", "bad").unwrap();
        assert!(matches!(c.load("ffee"), Some(Entry::Failed(m)) if m == "bad"));
        assert!(c.key(&d.path().join("none.jpg")).is_err());
    }
}
