//! Thumbnails of database images for the result list: decoded with the same limits as uploads,
//! scaled to fit a square, JPEG-encoded, and kept in a byte-bounded in-memory cache so a page of
//! results does not decode full-size images again on every query.

use std::collections::{HashMap, VecDeque};
use std::path::Path;
use std::sync::{Arc, Mutex};
use vpr_data::ImageLimits;

/// Render a JPEG thumbnail of the image at `path`, fitting inside `max_side` x `max_side`.
pub fn render(path: &Path, max_side: u32, limits: ImageLimits) -> Result<Vec<u8>, String> {
    let img = vpr_data::load_rgb(path, limits).map_err(|e| e.problem)?;
    let (w, h) = img.dimensions();
    let scale = (max_side as f64 / w.max(h) as f64).min(1.0);
    let (tw, th) = (((w as f64 * scale).round() as u32).max(1), ((h as f64 * scale).round() as u32).max(1));
    // Triangle (bilinear) filtering: thumbnails need to be recognisable, not sharp, and it is
    // several times cheaper than Lanczos on a 2-core machine.
    let small = if (tw, th) == (w, h) { img } else { image::imageops::resize(&img, tw, th, image::imageops::FilterType::Triangle) };
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 82)
        .encode_image(&small)
        .map_err(|e| format!("cannot encode thumbnail: {e}"))?;
    Ok(out)
}

/// A cache of encoded thumbnails bounded in total bytes; the oldest entry goes first (FIFO).
/// FIFO rather than LRU: the working set (a database's top matches) is small and re-rendering an
/// evicted thumbnail costs milliseconds, so the simpler policy is enough.
pub struct ThumbCache {
    max_bytes: usize,
    inner: Mutex<CacheInner>,
}

#[derive(Default)]
struct CacheInner {
    map: HashMap<(usize, u32), Arc<Vec<u8>>>,
    order: VecDeque<(usize, u32)>,
    bytes: usize,
}

impl ThumbCache {
    pub fn new(max_bytes: usize) -> Self {
        ThumbCache { max_bytes, inner: Mutex::default() }
    }

    pub fn get(&self, ordinal: usize, side: u32) -> Option<Arc<Vec<u8>>> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).map.get(&(ordinal, side)).cloned()
    }

    pub fn put(&self, ordinal: usize, side: u32, jpeg: Arc<Vec<u8>>) {
        if jpeg.len() > self.max_bytes {
            return;
        }
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        if g.map.contains_key(&(ordinal, side)) {
            return;
        }
        while g.bytes + jpeg.len() > self.max_bytes {
            let Some(old) = g.order.pop_front() else { break };
            if let Some(v) = g.map.remove(&old) {
                g.bytes -= v.len();
            }
        }
        g.bytes += jpeg.len();
        g.order.push_back((ordinal, side));
        g.map.insert((ordinal, side), jpeg);
    }

    /// Forgets every thumbnail (the database was swapped).
    pub fn clear(&self) {
        *self.inner.lock().unwrap_or_else(|p| p.into_inner()) = CacheInner::default();
    }

    /// Bytes held now (for tests and metrics).
    pub fn bytes(&self) -> usize {
        self.inner.lock().unwrap_or_else(|p| p.into_inner()).bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn shared(rel: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data").join(rel)
    }

    #[test]
    fn thumbnail_of_a_real_photo_fits_the_box() {
        let jpg = render(&shared("tokyo-pair/database/tokyo_db.png"), 160, ImageLimits::default()).unwrap();
        let img = image::load_from_memory(&jpg).unwrap();
        assert_eq!((img.width(), img.height()), (160, 120));
    }

    #[test]
    fn cache_stays_within_its_byte_bound() {
        let c = ThumbCache::new(1000);
        for i in 0..10 {
            c.put(i, 64, Arc::new(vec![0u8; 300]));
            assert!(c.bytes() <= 1000);
        }
        assert!(c.get(9, 64).is_some(), "the newest entry is kept");
        assert!(c.get(0, 64).is_none(), "the oldest entry was evicted");
        c.put(99, 64, Arc::new(vec![0u8; 5000]));
        assert!(c.get(99, 64).is_none(), "an entry larger than the whole cache is not stored");
    }
}
