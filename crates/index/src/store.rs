//! The on-disk index: a directory of immutable segments plus one atomically replaced `meta.json`.
//!
//! Building an index over a city takes long enough that it will be interrupted. The layout
//! follows tantivy: each [`IndexWriter::add`] writes a new segment (vectors, ordinal ids and item
//! metadata, each a checksummed [`segfile`](crate::segfile)) and then commits by rewriting
//! `meta.json` with [`vpr_data::write_atomic`]. `meta.json` is the only source of truth: segment
//! files it does not list are leftovers of an interrupted batch and are deleted on the next open.
//! So a crash loses at most the batch in flight, and since a resumed build skips items whose id
//! or path is already committed, no item is ever indexed twice.
//!
//! ```text
//! dir/meta.json             factory, metric, dim, model record, segments, trained index
//! dir/seg-000001.vec        vectors (f32, or f16 for FlatF16), count x dim
//! dir/seg-000001.ids        u64 ordinal ids (position in the index), count
//! dir/seg-000001.items      JSON array of ItemMeta, count
//! dir/index-000004.idx      a trained, serialised Index covering the first `covers` items
//! ```
//!
//! Per-item metadata lives in each segment's `.items` file, not in `meta.json` itself, so a
//! commit costs O(batch) rather than rewriting every item ever added.

use crate::factory::{Codec, IndexSpec};
use crate::index::Index;
use crate::segfile::{self, SegFile};
use crate::Metric;
use anyhow::{bail, ensure, Context, Result};
use half::f16;
use ndarray::{Array2, ArrayView2};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

pub const META_FILE: &str = "meta.json";
pub const META_FORMAT: &str = "vpr-index";
pub const META_VERSION: u32 = 1;

const KIND_F32: [u8; 4] = *b"VF32";
const KIND_F16: [u8; 4] = *b"VF16";
const KIND_IDS: [u8; 4] = *b"IDS8";
const KIND_ITEMS: [u8; 4] = *b"ITEM";
const KIND_INDEX: [u8; 4] = *b"INDX";

/// Caller-supplied metadata of one database item.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ItemMeta {
    /// Stable item id, e.g. `"<panorama>_<yaw>"`.
    pub id: String,
    /// Image path (as given by the caller).
    pub path: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lat: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lon: Option<f64>,
    /// Camera heading in degrees.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading: Option<f64>,
    /// Frame number, for sequence databases (a traverse without GPS).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<i64>,
}

/// The model artefact that produced the descriptors: an opaque JSON record and its sha256.
/// Descriptors from different models are not comparable, so a store refuses to mix them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelRecord {
    pub record: serde_json::Value,
    pub sha256: String,
}

/// One committed file of a segment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileRef {
    pub file: String,
    pub bytes: u64,
    pub crc32: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SegmentMeta {
    pub name: String,
    pub count: u64,
    /// Ordinal id of the first item in this segment.
    pub first: u64,
    pub vectors: FileRef,
    pub ids: FileRef,
    pub items: FileRef,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainedMeta {
    pub file: FileRef,
    /// The index holds the first `covers` items (later segments are added on load).
    pub covers: u64,
    pub seed: u64,
}

/// The contents of `meta.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    pub format: String,
    pub format_version: u32,
    pub factory: String,
    pub metric: Metric,
    pub dim: usize,
    /// "f32" or "f16": how segment vectors are stored.
    pub storage: String,
    pub model: ModelRecord,
    pub segments: Vec<SegmentMeta>,
    pub trained: Option<TrainedMeta>,
    /// Next number for a new file name (never reused, so a leftover cannot be mistaken).
    pub next_file: u64,
}

impl Meta {
    pub fn len(&self) -> u64 {
        self.segments.iter().map(|s| s.count).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn referenced(&self) -> HashSet<String> {
        let mut s: HashSet<String> =
            self.segments.iter().flat_map(|g| [g.vectors.file.clone(), g.ids.file.clone(), g.items.file.clone()]).collect();
        if let Some(t) = &self.trained {
            s.insert(t.file.file.clone());
        }
        s.insert(META_FILE.to_string());
        s
    }
}

fn read_meta(dir: &Path) -> Result<Meta> {
    let path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let meta: Meta = serde_json::from_str(&text).with_context(|| format!("{}: not a valid index meta file", path.display()))?;
    ensure!(meta.format == META_FORMAT, "{}: format {:?}, expected {META_FORMAT:?}", path.display(), meta.format);
    ensure!(meta.format_version == META_VERSION, "{}: format version {} not supported", path.display(), meta.format_version);
    Ok(meta)
}

fn write_meta(dir: &Path, meta: &Meta) -> Result<()> {
    let path = dir.join(META_FILE);
    let json = serde_json::to_vec_pretty(meta)?;
    vpr_data::write_atomic(&path, &json).with_context(|| format!("committing {}", path.display()))
}

/// Opens a file listed in meta and checks it is the one committed (size and crc recorded).
fn open_ref(dir: &Path, r: &FileRef, kind: [u8; 4]) -> Result<SegFile> {
    let path = dir.join(&r.file);
    let f = SegFile::open(&path, kind)?;
    let bytes = (segfile::HEADER_LEN as u64) + f.header.payload_len;
    ensure!(bytes == r.bytes && f.header.crc32 == r.crc32, "{}: does not match the committed file (size or checksum differs from {META_FILE})", path.display());
    Ok(f)
}

/// Appends items to an index directory, one committed segment per batch.
pub struct IndexWriter {
    dir: PathBuf,
    meta: Meta,
    ids: HashSet<String>,
    paths: HashSet<String>,
}

/// What one [`IndexWriter::add`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AddReport {
    pub added: usize,
    /// Items skipped because their id or path was already committed (or repeated in the batch).
    pub skipped: usize,
}

impl IndexWriter {
    /// Opens the directory, creating an empty index if it has no `meta.json`. An existing index
    /// must agree on factory, metric, dimension and model sha256 (resuming a build).
    pub fn open_or_create(dir: &Path, factory: &str, metric: Metric, dim: usize, model: ModelRecord) -> Result<IndexWriter> {
        let spec: IndexSpec = factory.parse()?;
        spec.check_dim(dim)?;
        if dir.join(META_FILE).exists() {
            let w = IndexWriter::open(dir)?;
            let m = &w.meta;
            let mp = dir.join(META_FILE);
            ensure!(m.factory == spec.to_string(), "{}: index is {}, not {spec}", mp.display(), m.factory);
            ensure!(m.metric == metric, "{}: index metric is {}, not {metric}", mp.display(), m.metric);
            ensure!(m.dim == dim, "{}: index dimension is {}, not {dim}", mp.display(), m.dim);
            ensure!(m.model.sha256 == model.sha256, "{}: index was built with model {}, not {}", mp.display(), m.model.sha256, model.sha256);
            return Ok(w);
        }
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let meta = Meta {
            format: META_FORMAT.into(),
            format_version: META_VERSION,
            factory: spec.to_string(),
            metric,
            dim,
            storage: if spec.codec == Codec::FlatF16 { "f16" } else { "f32" }.into(),
            model,
            segments: Vec::new(),
            trained: None,
            next_file: 1,
        };
        write_meta(dir, &meta)?;
        IndexWriter::open(dir)
    }

    /// Opens an existing index for appending; deletes files left by an uncommitted batch.
    pub fn open(dir: &Path) -> Result<IndexWriter> {
        let reader = IndexReader::open(dir)?;
        let referenced = reader.meta.referenced();
        let listing = std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))?;
        for entry in listing {
            let entry = entry.with_context(|| format!("listing {}", dir.display()))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let ours = name.starts_with("seg-") || name.starts_with("index-");
            if ours && !referenced.contains(&name) {
                std::fs::remove_file(entry.path()).with_context(|| format!("removing uncommitted {}", entry.path().display()))?;
            }
        }
        let ids = reader.items.iter().map(|m| m.id.clone()).collect();
        let paths = reader.items.iter().map(|m| m.path.clone()).collect();
        Ok(IndexWriter { dir: dir.to_path_buf(), meta: reader.meta, ids, paths })
    }

    pub fn meta(&self) -> &Meta {
        &self.meta
    }

    pub fn len(&self) -> usize {
        self.meta.len() as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// True if an item with this id or path is already committed (resume: skip it).
    pub fn is_committed(&self, item: &ItemMeta) -> bool {
        self.ids.contains(&item.id) || self.paths.contains(&item.path)
    }

    /// Writes one segment with the not-yet-committed items of the batch and commits it.
    pub fn add(&mut self, vectors: ArrayView2<f32>, items: &[ItemMeta]) -> Result<AddReport> {
        ensure!(vectors.nrows() == items.len(), "{} vectors but {} item records", vectors.nrows(), items.len());
        ensure!(vectors.ncols() == self.meta.dim, "{}-dimensional vectors for a {}-dimensional index", vectors.ncols(), self.meta.dim);
        let mut keep = Vec::new();
        let (mut seen_ids, mut seen_paths) = (HashSet::new(), HashSet::new());
        for (i, it) in items.iter().enumerate() {
            if !self.is_committed(it) && seen_ids.insert(it.id.as_str()) && seen_paths.insert(it.path.as_str()) {
                keep.push(i);
            }
        }
        let report = AddReport { added: keep.len(), skipped: items.len() - keep.len() };
        if keep.is_empty() {
            return Ok(report);
        }
        for &i in &keep {
            ensure!(vectors.row(i).iter().all(|v| v.is_finite()), "item {} has a non-finite descriptor", items[i].id);
        }
        let dim = self.meta.dim;
        let count = keep.len() as u64;
        let first = self.meta.len();
        let name = format!("seg-{:06}", self.meta.next_file);
        let write = |ext: &str, kind, dims, payload: &[u8]| -> Result<FileRef> {
            let file = format!("{name}.{ext}");
            let h = segfile::write(&self.dir.join(&file), kind, dims, count, payload)?;
            Ok(FileRef { file, bytes: segfile::HEADER_LEN as u64 + h.payload_len, crc32: h.crc32 })
        };
        let flat: Vec<f32> = keep.iter().flat_map(|&i| vectors.row(i).to_vec()).collect();
        let vec_ref = if self.meta.storage == "f16" {
            let bits: Vec<u16> = flat.iter().map(|&x| f16::from_f32(x).to_bits()).collect();
            write("vec", KIND_F16, dim as u32, &segfile::le_bytes_u16(&bits))?
        } else {
            write("vec", KIND_F32, dim as u32, &segfile::le_bytes_f32(&flat))?
        };
        let ords: Vec<u64> = (first..first + count).collect();
        let ids_ref = write("ids", KIND_IDS, 1, &segfile::le_bytes_u64(&ords))?;
        let metas: Vec<&ItemMeta> = keep.iter().map(|&i| &items[i]).collect();
        let items_ref = write("items", KIND_ITEMS, 0, &serde_json::to_vec(&metas)?)?;
        let mut next = self.meta.clone();
        next.segments.push(SegmentMeta { name, count, first, vectors: vec_ref, ids: ids_ref, items: items_ref });
        next.next_file += 1;
        write_meta(&self.dir, &next)?;
        self.meta = next;
        for it in metas {
            self.ids.insert(it.id.clone());
            self.paths.insert(it.path.clone());
        }
        Ok(report)
    }

    /// Trains the factory's index on all committed vectors, saves it and commits it.
    pub fn build_index(&mut self, seed: u64) -> Result<Index> {
        let reader = IndexReader::open(&self.dir)?;
        let vectors = reader.vectors()?;
        ensure!(vectors.nrows() > 0, "{}: no items to index", self.dir.display());
        let index = Index::build(&self.meta.factory, vectors.view(), self.meta.metric, seed)?;
        let file = format!("index-{:06}.idx", self.meta.next_file);
        let h = segfile::write(&self.dir.join(&file), KIND_INDEX, self.meta.dim as u32, index.len() as u64, &index.to_bytes())?;
        let mut next = self.meta.clone();
        let old = next.trained.take();
        next.trained = Some(TrainedMeta { file: FileRef { file, bytes: segfile::HEADER_LEN as u64 + h.payload_len, crc32: h.crc32 }, covers: index.len() as u64, seed });
        next.next_file += 1;
        write_meta(&self.dir, &next)?;
        self.meta = next;
        if let Some(old) = old {
            // Unreferenced since the commit above; a failure here only leaves a file for the next open to remove.
            let _ = std::fs::remove_file(self.dir.join(old.file.file));
        }
        Ok(index)
    }
}

/// A read-only, verified view of a committed index directory.
pub struct IndexReader {
    dir: PathBuf,
    meta: Meta,
    segments: Vec<(SegFile, SegFile)>,
    items: Vec<ItemMeta>,
}

impl IndexReader {
    /// Reads `meta.json` and opens (maps and checksums) every committed segment.
    pub fn open(dir: &Path) -> Result<IndexReader> {
        let meta = read_meta(dir)?;
        let vkind = if meta.storage == "f16" { KIND_F16 } else { KIND_F32 };
        let mut segments = Vec::new();
        let mut items = Vec::new();
        let mut expect_first = 0;
        for s in &meta.segments {
            let v = open_ref(dir, &s.vectors, vkind)?;
            let ids = open_ref(dir, &s.ids, KIND_IDS)?;
            let it = open_ref(dir, &s.items, KIND_ITEMS)?;
            for f in [&v, &ids, &it] {
                ensure!(f.header.count == s.count, "{}: holds {} items, {META_FILE} says {}", f.path.display(), f.header.count, s.count);
            }
            ensure!(v.header.dims as usize == meta.dim, "{}: dimension {}, index is {}", v.path.display(), v.header.dims, meta.dim);
            ensure!(s.first == expect_first, "{}: segment {} starts at item {}, expected {expect_first}", dir.join(META_FILE).display(), s.name, s.first);
            let ords = ids.u64s()?;
            ensure!(ords.iter().copied().eq(s.first..s.first + s.count), "{}: ordinal ids are not {}..{}", ids.path.display(), s.first, s.first + s.count);
            let metas: Vec<ItemMeta> = serde_json::from_slice(it.payload()).with_context(|| format!("{}: bad item metadata", it.path.display()))?;
            ensure!(metas.len() as u64 == s.count, "{}: {} item records, expected {}", it.path.display(), metas.len(), s.count);
            items.extend(metas);
            expect_first += s.count;
            segments.push((v, ids));
        }
        Ok(IndexReader { dir: dir.to_path_buf(), meta, segments, items })
    }

    pub fn meta(&self) -> &Meta {
        &self.meta
    }

    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Item metadata, indexed by ordinal id (the ids [`Index::search`] returns).
    pub fn items(&self) -> &[ItemMeta] {
        &self.items
    }

    /// All committed vectors as one n x dim f32 matrix.
    pub fn vectors(&self) -> Result<Array2<f32>> {
        let mut out = Vec::with_capacity(self.len() * self.meta.dim);
        for (v, _) in &self.segments {
            match v.header.kind {
                KIND_F16 => out.extend(v.u16s()?.iter().map(|&b| f16::from_bits(b).to_f32())),
                _ => out.extend_from_slice(v.f32s()?),
            }
        }
        Array2::from_shape_vec((self.len(), self.meta.dim), out).with_context(|| format!("{}: vector data does not match item count", self.dir.display()))
    }

    /// The searchable index: the committed trained index plus any later segments, or (with
    /// none trained) an index built now from all vectors with `seed`.
    pub fn index(&self, seed: u64) -> Result<Index> {
        let vectors = self.vectors()?;
        let Some(t) = &self.meta.trained else {
            ensure!(vectors.nrows() > 0, "{}: no items to index", self.dir.display());
            return Index::build(&self.meta.factory, vectors.view(), self.meta.metric, seed);
        };
        let f = open_ref(&self.dir, &t.file, KIND_INDEX)?;
        let mut index = Index::from_bytes(f.payload(), &f.path.display().to_string())?;
        if index.len() as u64 != t.covers || t.covers > vectors.nrows() as u64 || index.dim() != self.meta.dim || index.factory() != self.meta.factory {
            bail!("{}: trained index does not match {META_FILE} (covers {}, holds {})", f.path.display(), t.covers, index.len());
        }
        index.add(vectors.slice(ndarray::s![t.covers as usize.., ..]))?;
        Ok(index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    fn model() -> ModelRecord {
        ModelRecord { record: serde_json::json!({"name": "test-model"}), sha256: "ab".repeat(32) }
    }

    fn batch(start: usize, n: usize, d: usize) -> (Array2<f32>, Vec<ItemMeta>) {
        let v = Array2::from_shape_fn((n, d), |(i, t)| ((start + i) * 31 + t * 7) as f32 % 13.0 - 6.0);
        let items = (start..start + n)
            .map(|i| ItemMeta { id: format!("p{i}"), path: format!("img/{i}.jpg"), lat: Some(36.3 + i as f64 * 1e-4), lon: Some(127.4), heading: Some(45.0 * (i % 8) as f64), frame: None })
            .collect();
        (v, items)
    }

    #[test]
    fn append_reopen_resume_without_duplicates() {
        let dir = tempfile::tempdir().unwrap();
        let d = 8;
        let mut w = IndexWriter::open_or_create(dir.path(), "Flat", Metric::L2, d, model()).unwrap();
        let (v, m) = batch(0, 10, d);
        assert_eq!(w.add(v.view(), &m).unwrap(), AddReport { added: 10, skipped: 0 });
        // Resuming the same batch plus new items adds only the new ones.
        let (v2, m2) = batch(5, 10, d);
        let mut w = IndexWriter::open_or_create(dir.path(), "Flat", Metric::L2, d, model()).unwrap();
        assert_eq!(w.add(v2.view(), &m2).unwrap(), AddReport { added: 5, skipped: 5 });
        let r = IndexReader::open(dir.path()).unwrap();
        assert_eq!(r.len(), 15);
        assert_eq!(r.items()[12], m2[7]);
        let all = r.vectors().unwrap();
        assert_eq!(all.row(14), v2.row(9));
        // Search through the store: item 3 finds itself.
        let idx = r.index(0).unwrap();
        let (_, ids) = idx.search(all.slice(ndarray::s![3..4, ..]), 1, 1).unwrap();
        assert_eq!(ids[[0, 0]], 3);
        // A different model or dimension is refused.
        let other = ModelRecord { record: serde_json::json!({}), sha256: "cd".repeat(32) };
        assert!(IndexWriter::open_or_create(dir.path(), "Flat", Metric::L2, d, other).is_err());
        assert!(IndexWriter::open_or_create(dir.path(), "Flat", Metric::L2, 4, model()).is_err());
    }

    #[test]
    fn uncommitted_segment_is_invisible_and_cleaned() {
        let dir = tempfile::tempdir().unwrap();
        let d = 4;
        let mut w = IndexWriter::open_or_create(dir.path(), "FlatF16", Metric::InnerProduct, d, model()).unwrap();
        let (v, m) = batch(0, 6, d);
        w.add(v.view(), &m).unwrap();
        // Simulate a crash between writing a segment's files and committing meta.json.
        let meta_before = std::fs::read(dir.path().join(META_FILE)).unwrap();
        let (v2, m2) = batch(6, 4, d);
        w.add(v2.view(), &m2).unwrap();
        std::fs::write(dir.path().join(META_FILE), &meta_before).unwrap();
        let r = IndexReader::open(dir.path()).unwrap();
        assert_eq!(r.len(), 6, "only the committed batch is visible");
        assert_eq!(r.meta().storage, "f16");
        // Reopening for writing removes the orphans, and the lost batch can be added again.
        let mut w = IndexWriter::open(dir.path()).unwrap();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1 + 3);
        assert_eq!(w.add(v2.view(), &m2).unwrap().added, 4);
        assert_eq!(IndexReader::open(dir.path()).unwrap().len(), 10);
    }

    #[test]
    fn truncated_and_corrupted_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let d = 4;
        let mut w = IndexWriter::open_or_create(dir.path(), "Flat", Metric::L2, d, model()).unwrap();
        let (v, m) = batch(0, 6, d);
        w.add(v.view(), &m).unwrap();
        let vec_file = dir.path().join(&w.meta().segments[0].vectors.file);
        let good = std::fs::read(&vec_file).unwrap();

        std::fs::write(&vec_file, &good[..good.len() - 3]).unwrap();
        let err = format!("{:#}", IndexReader::open(dir.path()).err().unwrap());
        assert!(err.contains("seg-000001.vec") && err.contains("truncated"), "{err}");

        std::fs::write(&vec_file, &good[..10]).unwrap();
        let err = format!("{:#}", IndexReader::open(dir.path()).err().unwrap());
        assert!(err.contains("seg-000001.vec") && err.contains("truncated"), "{err}");

        let mut flipped = good.clone();
        let last = flipped.len() - 1;
        flipped[last] ^= 0x40;
        std::fs::write(&vec_file, &flipped).unwrap();
        let err = format!("{:#}", IndexReader::open(dir.path()).err().unwrap());
        assert!(err.contains("seg-000001.vec") && err.contains("checksum"), "{err}");

        std::fs::write(&vec_file, &good).unwrap();
        std::fs::write(dir.path().join(META_FILE), b"{ not json").unwrap();
        let err = format!("{:#}", IndexReader::open(dir.path()).err().unwrap());
        assert!(err.contains("meta.json"), "{err}");
    }

    #[test]
    fn trained_index_is_saved_and_extended() {
        let dir = tempfile::tempdir().unwrap();
        let d = 8;
        let mut w = IndexWriter::open_or_create(dir.path(), "IVF4,Flat", Metric::L2, d, model()).unwrap();
        let (v, m) = batch(0, 300, d);
        w.add(v.view(), &m).unwrap();
        let built = w.build_index(1).unwrap();
        let (v2, m2) = batch(300, 20, d);
        w.add(v2.view(), &m2).unwrap();
        let r = IndexReader::open(dir.path()).unwrap();
        let idx = r.index(1).unwrap();
        assert_eq!(idx.len(), 320);
        let q = v2.slice(ndarray::s![..1, ..]);
        // Probing every list is exact: the vector of item 300 (added after training) is found.
        let (s, ids) = idx.search(q, 1, 4).unwrap();
        assert_eq!(s[[0, 0]], 0.0);
        assert_eq!(r.vectors().unwrap().row(ids[[0, 0]] as usize), v2.row(0));
        assert_eq!(built.len(), 300);
        // Rebuilding replaces the old snapshot file.
        w.build_index(2).unwrap();
        let idx_files = std::fs::read_dir(dir.path()).unwrap().filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("index-")).count();
        assert_eq!(idx_files, 1);
    }
}
