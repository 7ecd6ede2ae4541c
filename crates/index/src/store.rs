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
//! dir/seg-000001.items      JSON array of Place (id, path, position, heading), count
//! dir/seg-000001.lf         local features per item, for re-ranking (when the index keeps them)
//! dir/index-000004.idx      a trained, serialised Index covering the first `covers` items
//! ```
//!
//! Per-item metadata lives in each segment's `.items` file, not in `meta.json` itself, so a
//! commit costs O(batch) rather than rewriting every item ever added.

use crate::factory::{Codec, IndexSpec};
use crate::features::{FeatureFile, FeaturesRef, StoredFeatures, KIND_FEATURES};
use crate::index::Index;
use crate::segfile::{self, SegFile};
use crate::Metric;
use vpr_core::Place;
use anyhow::{bail, ensure, Context, Result};
use half::f16;
use ndarray::{Array2, ArrayView2};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::sync::Arc;
use std::path::{Path, PathBuf};

pub const META_FILE: &str = "meta.json";
pub const META_FORMAT: &str = "vpr-index";
/// Version 2: no per-segment `.ids` files (a segment's ordinals are `first..first + count`),
/// typed storage, `heading_deg`. Version 1 directories are read (their `.ids` files are kept until
/// a merge rewrites the segment).
pub const META_VERSION: u32 = 2;

const KIND_F32: [u8; 4] = *b"VF32";
const KIND_F16: [u8; 4] = *b"VF16";
const KIND_ITEMS: [u8; 4] = *b"ITEM";
const KIND_INDEX: [u8; 4] = *b"INDX";

/// How segment vectors are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Storage {
    F32,
    F16,
}

impl Storage {
    fn kind(self) -> [u8; 4] {
        match self {
            Storage::F32 => KIND_F32,
            Storage::F16 => KIND_F16,
        }
    }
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
    /// Index format 1 wrote the ordinals of each segment to a file; they always equal
    /// `first..first + count`, so format 2 writes none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ids: Option<FileRef>,
    pub items: FileRef,
    /// Per-item local features (`crate::features`), when the index keeps them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<FileRef>,
}

/// What the index's stored local features are: how they were made (a re-ranking name such as
/// `rerank(xfeat;k=100)`, recorded by whoever builds the index) and their descriptor dimension.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LocalFeaturesMeta {
    pub spec: String,
    pub dim: usize,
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
    /// How segment vectors are stored.
    pub storage: Storage,
    pub model: ModelRecord,
    pub segments: Vec<SegmentMeta>,
    pub trained: Option<TrainedMeta>,
    /// Next number for a new file name (never reused, so a leftover cannot be mistaken).
    pub next_file: u64,
    /// The local features every item carries (None: the index stores none and cannot
    /// re-rank).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub local_features: Option<LocalFeaturesMeta>,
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
            self.segments.iter().flat_map(|g| [Some(&g.vectors), g.ids.as_ref(), Some(&g.items), g.features.as_ref()]).flatten().map(|f| f.file.clone()).collect();
        if let Some(t) = &self.trained {
            s.insert(t.file.file.clone());
        }
        s.insert(META_FILE.to_string());
        s
    }
}

/// Takes the directory's writer lock, or says who holds it.
fn take_lock(dir: &Path) -> Result<std::fs::File> {
    let path = dir.join(LOCK_FILE);
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .with_context(|| format!("opening {}", path.display()))?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => {
            bail!("{}: another vpr process is writing this index (it holds {LOCK_FILE}); wait for it to finish", dir.display())
        }
        Err(std::fs::TryLockError::Error(e)) => Err(e).with_context(|| format!("locking {}", path.display())),
    }
}

fn read_meta(dir: &Path) -> Result<Meta> {
    let path = dir.join(META_FILE);
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let meta: Meta = serde_json::from_str(&text).with_context(|| format!("{}: not a valid index meta file", path.display()))?;
    ensure!(meta.format == META_FORMAT, "{}: format {:?}, expected {META_FORMAT:?}", path.display(), meta.format);
    ensure!(
        (1..=META_VERSION).contains(&meta.format_version),
        "{}: index format version {} is newer than this vpr reads ({META_VERSION})",
        path.display(),
        meta.format_version
    );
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

/// The lock file a writer holds for as long as it lives (tantivy's model: one writer at a time,
/// readers never wait).
pub const LOCK_FILE: &str = "writer.lock";

/// Segments beyond which a commit merges the smallest run of [`MERGE_WINDOW`] neighbours, so an
/// index built in many commits (a city at 256 images per commit is ~1,000) stays a few dozen
/// files however it was built.
pub const MAX_SEGMENTS: usize = 24;
pub const MERGE_WINDOW: usize = 8;

/// Appends items to an index directory, one committed segment per batch.
pub struct IndexWriter {
    dir: PathBuf,
    meta: Meta,
    ids: HashSet<String>,
    paths: HashSet<String>,
    /// Held (an exclusive OS file lock) until the writer is dropped.
    _lock: std::fs::File,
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
        Self::open_or_create_with(dir, factory, metric, dim, model, None)
    }

    /// [`IndexWriter::open_or_create`] for an index whose items carry local features.
    pub fn open_or_create_with(
        dir: &Path,
        factory: &str,
        metric: Metric,
        dim: usize,
        model: ModelRecord,
        local_features: Option<LocalFeaturesMeta>,
    ) -> Result<IndexWriter> {
        let spec: IndexSpec = factory.parse()?;
        spec.check_dim(dim)?;
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        // The lock is taken before looking for meta.json, so two builds started at once cannot
        // both create the index (the second would overwrite the first's commits).
        let lock = take_lock(dir)?;
        if dir.join(META_FILE).exists() {
            let w = IndexWriter::open_locked(dir, lock)?;
            let m = &w.meta;
            let mp = dir.join(META_FILE);
            ensure!(m.factory == spec.to_string(), "{}: index is {}, not {spec}", mp.display(), m.factory);
            ensure!(m.metric == metric, "{}: index metric is {}, not {metric}", mp.display(), m.metric);
            ensure!(m.dim == dim, "{}: index dimension is {}, not {dim}", mp.display(), m.dim);
            ensure!(m.model.sha256 == model.sha256, "{}: index was built with model {}, not {}", mp.display(), m.model.sha256, model.sha256);
            if let Some(lf) = &local_features {
                ensure!(
                    m.local_features.as_ref() == Some(lf),
                    "{}: the index stores local features {:?}, not {} (build a new index to change them)",
                    mp.display(),
                    m.local_features.as_ref().map(|l| l.spec.as_str()).unwrap_or("none"),
                    lf.spec
                );
            }
            return Ok(w);
        }
        let meta = Meta {
            format: META_FORMAT.into(),
            format_version: META_VERSION,
            factory: spec.to_string(),
            metric,
            dim,
            storage: if spec.codec == Codec::FlatF16 { Storage::F16 } else { Storage::F32 },
            model,
            segments: Vec::new(),
            trained: None,
            next_file: 1,
            local_features,
        };
        write_meta(dir, &meta)?;
        IndexWriter::open_locked(dir, lock)
    }

    /// Opens an existing index for appending; deletes files left by an uncommitted batch. Fails
    /// at once with a clear error while another process (or writer) holds the index.
    pub fn open(dir: &Path) -> Result<IndexWriter> {
        ensure!(dir.join(META_FILE).exists(), "{}: no index here ({META_FILE} missing)", dir.display());
        IndexWriter::open_locked(dir, take_lock(dir)?)
    }

    fn open_locked(dir: &Path, lock: std::fs::File) -> Result<IndexWriter> {
        let reader = IndexReader::open(dir)?;
        let referenced = reader.meta.referenced();
        let listing = std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))?;
        for entry in listing {
            let entry = entry.with_context(|| format!("listing {}", dir.display()))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let ours = name.starts_with("seg-") || name.starts_with("index-") || name.starts_with(".tmp");
            if ours && !referenced.contains(&name) {
                std::fs::remove_file(entry.path()).with_context(|| format!("removing uncommitted {}", entry.path().display()))?;
            }
        }
        let ids = reader.items.iter().map(|m| m.id.clone()).collect();
        let paths = reader.items.iter().map(|m| m.path.clone()).collect();
        Ok(IndexWriter { dir: dir.to_path_buf(), meta: reader.meta, ids, paths, _lock: lock })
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
    pub fn is_committed(&self, item: &Place) -> bool {
        self.ids.contains(&item.id) || self.paths.contains(&item.path)
    }

    /// Writes one segment with the not-yet-committed items of the batch and commits it.
    pub fn add(&mut self, vectors: ArrayView2<f32>, items: &[Place]) -> Result<AddReport> {
        self.add_with(vectors, items, None)
    }

    /// [`IndexWriter::add`] with each item's local features (required when the index keeps
    /// them, refused when it does not).
    pub fn add_with(&mut self, vectors: ArrayView2<f32>, items: &[Place], features: Option<&[StoredFeatures]>) -> Result<AddReport> {
        ensure!(vectors.nrows() == items.len(), "{} vectors but {} item records", vectors.nrows(), items.len());
        match (&self.meta.local_features, features) {
            (Some(_), Some(f)) => ensure!(f.len() == items.len(), "{} feature sets for {} items", f.len(), items.len()),
            (Some(lf), None) => bail!("this index stores local features ({}) with every item; add them", lf.spec),
            (None, Some(_)) => bail!("this index stores no local features; build it with them to keep them"),
            (None, None) => {}
        }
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
        let vec_ref = match self.meta.storage {
            Storage::F16 => {
                let bits: Vec<u16> = flat.iter().map(|&x| f16::from_f32(x).to_bits()).collect();
                write("vec", KIND_F16, dim as u32, &segfile::le_bytes_u16(&bits))?
            }
            Storage::F32 => write("vec", KIND_F32, dim as u32, &segfile::le_bytes_f32(&flat))?,
        };
        let metas: Vec<&Place> = keep.iter().map(|&i| &items[i]).collect();
        let items_ref = write("items", KIND_ITEMS, 0, &serde_json::to_vec(&metas)?)?;
        let features_ref = match (&self.meta.local_features, features) {
            (Some(lf), Some(f)) => {
                let chosen: Vec<&StoredFeatures> = keep.iter().map(|&i| &f[i]).collect();
                Some(write("lf", KIND_FEATURES, lf.dim as u32, &crate::features::encode(&chosen, lf.dim)?)?)
            }
            _ => None,
        };
        let mut next = self.meta.clone();
        next.segments.push(SegmentMeta { name, count, first, vectors: vec_ref, ids: None, items: items_ref, features: features_ref });
        next.next_file += 1;
        next.format_version = META_VERSION;
        write_meta(&self.dir, &next)?;
        self.meta = next;
        for it in metas {
            self.ids.insert(it.id.clone());
            self.paths.insert(it.path.clone());
        }
        self.merge_if_needed()?;
        Ok(report)
    }

    /// Keeps the segment count at most [`MAX_SEGMENTS`]: while it is larger, the run of
    /// [`MERGE_WINDOW`] neighbouring segments holding the fewest items is merged into one.
    fn merge_if_needed(&mut self) -> Result<()> {
        while self.meta.segments.len() > MAX_SEGMENTS {
            let n = self.meta.segments.len();
            let w = MERGE_WINDOW.min(n);
            let sums: Vec<u64> = (0..=n - w).map(|i| self.meta.segments[i..i + w].iter().map(|s| s.count).sum()).collect();
            let start = (0..sums.len()).min_by_key(|&i| (sums[i], std::cmp::Reverse(i))).unwrap_or(0);
            self.merge(start..start + w)?;
        }
        Ok(())
    }

    /// Merges every segment into one (`vpr index compact`); returns how many segments were merged.
    pub fn compact(&mut self) -> Result<usize> {
        let n = self.meta.segments.len();
        if n > 1 {
            self.merge(0..n)?;
        }
        Ok(n)
    }

    /// Rewrites the neighbouring segments `range` as one, crash-safe like a commit: the merged
    /// files are written under new names first (unreferenced, so a crash leaves only leftovers
    /// the next open removes), `meta.json` is replaced atomically, and only then are the old files
    /// deleted (a reader that mapped them keeps its maps). Ordinals do not change.
    fn merge(&mut self, range: std::ops::Range<usize>) -> Result<()> {
        if range.len() < 2 {
            return Ok(());
        }
        let olds: Vec<SegmentMeta> = self.meta.segments[range.clone()].to_vec();
        let vkind = self.meta.storage.kind();
        let mut vecs = Vec::with_capacity(olds.len());
        let mut items: Vec<Place> = Vec::new();
        for s in &olds {
            vecs.push(open_ref(&self.dir, &s.vectors, vkind)?);
            let it = open_ref(&self.dir, &s.items, KIND_ITEMS)?;
            let metas: Vec<Place> = serde_json::from_slice(it.payload()).with_context(|| format!("{}: bad item metadata", it.path.display()))?;
            items.extend(metas);
        }
        let count: u64 = olds.iter().map(|s| s.count).sum();
        let name = format!("seg-{:06}", self.meta.next_file);
        let parts: Vec<&[u8]> = vecs.iter().map(|v| v.payload()).collect();
        let vfile = format!("{name}.vec");
        let h = segfile::write_parts(&self.dir.join(&vfile), vkind, self.meta.dim as u32, count, &parts)?;
        let vectors = FileRef { file: vfile, bytes: segfile::HEADER_LEN as u64 + h.payload_len, crc32: h.crc32 };
        let ifile = format!("{name}.items");
        let h = segfile::write(&self.dir.join(&ifile), KIND_ITEMS, 0, count, &serde_json::to_vec(&items)?)?;
        let items_ref = FileRef { file: ifile, bytes: segfile::HEADER_LEN as u64 + h.payload_len, crc32: h.crc32 };
        drop(vecs);
        let features = match &self.meta.local_features {
            None => None,
            Some(lf) => {
                // Sections are concatenated file by file; only the offsets are rebased.
                let files: Vec<FeatureFile> = olds
                    .iter()
                    .map(|s| {
                        let r = s.features.as_ref().context("a segment without its local features")?;
                        FeatureFile::new(Arc::new(open_ref(&self.dir, r, KIND_FEATURES)?))
                    })
                    .collect::<Result<_>>()?;
                let chunk: Vec<StoredFeatures> = files.iter().flat_map(|f| (0..f.len()).filter_map(|i| f.get(i).map(|r| r.to_owned()))).collect();
                let refs: Vec<&StoredFeatures> = chunk.iter().collect();
                let ffile = format!("{name}.lf");
                let h = segfile::write(&self.dir.join(&ffile), KIND_FEATURES, lf.dim as u32, count, &crate::features::encode(&refs, lf.dim)?)?;
                Some(FileRef { file: ffile, bytes: segfile::HEADER_LEN as u64 + h.payload_len, crc32: h.crc32 })
            }
        };
        let mut next = self.meta.clone();
        let merged = SegmentMeta { name, count, first: olds[0].first, vectors, ids: None, items: items_ref, features };
        next.segments.splice(range, [merged]);
        next.next_file += 1;
        next.format_version = META_VERSION;
        write_meta(&self.dir, &next)?;
        self.meta = next;
        for s in &olds {
            for f in [Some(&s.vectors), s.ids.as_ref(), Some(&s.items), s.features.as_ref()].into_iter().flatten() {
                // Unreferenced since the commit; a failure only leaves a file the next open removes.
                let _ = std::fs::remove_file(self.dir.join(&f.file));
            }
        }
        Ok(())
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
    segments: Vec<Arc<SegFile>>,
    /// Per segment, its local features (when the index keeps them).
    features: Vec<Option<FeatureFile>>,
    items: Vec<Place>,
}

impl IndexReader {
    /// Reads `meta.json` and opens (maps and checksums) every committed segment.
    ///
    /// A writer that merges segments deletes the merged files right after committing the
    /// `meta.json` that no longer names them, so a reader that read the previous `meta.json` may
    /// find one of its files gone. That is not damage: a newer snapshot exists, so the reader
    /// reads `meta.json` again (a few times at most; a file missing while `meta.json` stays the
    /// same is an error, named). Once open, a reader keeps its maps whatever the writer deletes.
    pub fn open(dir: &Path) -> Result<IndexReader> {
        let mut tries = 0;
        loop {
            let before = std::fs::read(dir.join(META_FILE)).ok();
            match Self::open_snapshot(dir) {
                Ok(r) => return Ok(r),
                Err(e) => {
                    let missing = e.chain().any(|c| c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::NotFound));
                    let moved_on = before.is_some() && std::fs::read(dir.join(META_FILE)).ok() != before;
                    tries += 1;
                    if !(missing && moved_on) || tries >= 16 {
                        return Err(e);
                    }
                }
            }
        }
    }

    fn open_snapshot(dir: &Path) -> Result<IndexReader> {
        let meta = read_meta(dir)?;
        let vkind = meta.storage.kind();
        let mut segments = Vec::new();
        let mut features = Vec::new();
        let mut items = Vec::new();
        let mut expect_first = 0;
        for s in &meta.segments {
            let v = open_ref(dir, &s.vectors, vkind)?;
            let it = open_ref(dir, &s.items, KIND_ITEMS)?;
            for f in [&v, &it] {
                ensure!(f.header.count == s.count, "{}: holds {} items, {META_FILE} says {}", f.path.display(), f.header.count, s.count);
            }
            ensure!(v.header.dims as usize == meta.dim, "{}: dimension {}, index is {}", v.path.display(), v.header.dims, meta.dim);
            ensure!(s.first == expect_first, "{}: segment {} starts at item {}, expected {expect_first}", dir.join(META_FILE).display(), s.name, s.first);
            let metas: Vec<Place> = serde_json::from_slice(it.payload()).with_context(|| format!("{}: bad item metadata", it.path.display()))?;
            ensure!(metas.len() as u64 == s.count, "{}: {} item records, expected {}", it.path.display(), metas.len(), s.count);
            items.extend(metas);
            expect_first += s.count;
            segments.push(Arc::new(v));
            features.push(match (&meta.local_features, &s.features) {
                (Some(lf), Some(r)) => {
                    let f = FeatureFile::new(Arc::new(open_ref(dir, r, KIND_FEATURES)?))?;
                    ensure!(f.len() as u64 == s.count && f.dim() == lf.dim, "{}: feature file of {} items of dimension {}, expected {} of {}", dir.join(&r.file).display(), f.len(), f.dim(), s.count, lf.dim);
                    Some(f)
                }
                (Some(_), None) => bail!("{}: segment {} lacks the local features the index keeps", dir.join(META_FILE).display(), s.name),
                (None, _) => None,
            });
        }
        Ok(IndexReader { dir: dir.to_path_buf(), meta, segments, features, items })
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
    pub fn items(&self) -> &[Place] {
        &self.items
    }

    /// Item `ordinal`'s stored local features (None when the index keeps none).
    pub fn local_features(&self, ordinal: usize) -> Option<FeaturesRef<'_>> {
        let s = self.meta.segments.partition_point(|s| s.first + s.count <= ordinal as u64);
        let seg = self.meta.segments.get(s)?;
        self.features.get(s)?.as_ref()?.get(ordinal - seg.first as usize)
    }

    /// All committed vectors as one n x dim f32 matrix.
    pub fn vectors(&self) -> Result<Array2<f32>> {
        let mut out = Vec::with_capacity(self.len() * self.meta.dim);
        for v in &self.segments {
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
        let spec: IndexSpec = self.meta.factory.parse()?;
        if self.meta.trained.is_none() && spec.ivf.is_none() && spec.opq.is_none() && spec.pq_m().is_none() {
            // Exact search needs no training: serve the committed vectors from their maps.
            return Index::flat_mapped(spec, self.meta.metric, self.meta.dim, self.segments.clone());
        }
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

    fn batch(start: usize, n: usize, d: usize) -> (Array2<f32>, Vec<Place>) {
        let v = Array2::from_shape_fn((n, d), |(i, t)| ((start + i) * 31 + t * 7) as f32 % 13.0 - 6.0);
        let items = (start..start + n)
            .map(|i| Place { id: format!("p{i}"), path: format!("img/{i}.jpg"), lat: Some(36.3 + i as f64 * 1e-4), lon: Some(127.4), heading_deg: Some(45.0 * (i % 8) as f64), frame: None })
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
        drop(w);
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
        drop(w);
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
        assert_eq!(r.meta().storage, Storage::F16);
        // Reopening for writing removes the orphans, and the lost batch can be added again.
        drop(w);
        let mut w = IndexWriter::open(dir.path()).unwrap();
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1 + 2 + 1, "meta, one segment (vectors + items), the lock");
        assert_eq!(w.add(v2.view(), &m2).unwrap().added, 4);
        assert_eq!(IndexReader::open(dir.path()).unwrap().len(), 10);
    }

    #[test]
    fn a_second_writer_is_refused_while_the_first_holds_the_lock() {
        let dir = tempfile::tempdir().unwrap();
        let w = IndexWriter::open_or_create(dir.path(), "Flat", Metric::L2, 4, model()).unwrap();
        let err = format!("{:#}", IndexWriter::open(dir.path()).err().unwrap());
        assert!(err.contains("another vpr process is writing"), "{err}");
        assert!(IndexWriter::open_or_create(dir.path(), "Flat", Metric::L2, 4, model()).is_err());
        // Readers are never blocked.
        assert_eq!(IndexReader::open(dir.path()).unwrap().len(), 0);
        drop(w);
        IndexWriter::open(dir.path()).unwrap();
    }

    /// Many small commits stay a bounded number of segments; merged segments keep every item
    /// once, in order, with the same vectors; an interrupted merge (files written, meta.json not
    /// replaced) leaves the index as it was and its files are removed on the next open.
    #[test]
    fn segments_are_merged_crash_safely() {
        let dir = tempfile::tempdir().unwrap();
        let d = 4;
        let mut w = IndexWriter::open_or_create(dir.path(), "FlatF16", Metric::InnerProduct, d, model()).unwrap();
        let mut all = Vec::new();
        for b in 0..60 {
            let (v, m) = batch(b * 3, 3, d);
            w.add(v.view(), &m).unwrap();
            all.push((v, m));
        }
        assert!(w.meta().segments.len() <= MAX_SEGMENTS, "{} segments", w.meta().segments.len());
        let r = IndexReader::open(dir.path()).unwrap();
        assert_eq!(r.len(), 180);
        let want_items: Vec<Place> = all.iter().flat_map(|(_, m)| m.clone()).collect();
        assert_eq!(r.items(), &want_items[..]);
        let vecs = r.vectors().unwrap();
        for (i, (v, _)) in all.iter().enumerate() {
            for j in 0..3 {
                let got = vecs.row(i * 3 + j);
                for (a, b) in got.iter().zip(v.row(j)) {
                    assert!((a - b).abs() <= 4e-3 * b.abs().max(1.0), "item {}: {a} vs {b}", i * 3 + j);
                }
            }
        }
        // Only referenced files (plus meta and the lock) remain.
        let files: Vec<String> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        let n = w.meta().segments.len();
        assert_eq!(files.len(), 2 * n + 2, "{files:?}");
        assert_eq!(w.compact().unwrap(), n);
        assert_eq!(w.meta().segments.len(), 1);
        assert_eq!(IndexReader::open(dir.path()).unwrap().items(), &want_items[..]);

        // A crash inside a compaction, after the merged files are written and before meta.json
        // is replaced: the state is "old meta.json, old files, new unreferenced files".
        let dir2 = tempfile::tempdir().unwrap();
        let mut w2 = IndexWriter::open_or_create(dir2.path(), "Flat", Metric::InnerProduct, d, model()).unwrap();
        for (v, m) in &all[..10] {
            w2.add(v.view(), m).unwrap();
        }
        let saved: Vec<(std::path::PathBuf, Vec<u8>)> = std::fs::read_dir(dir2.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
            .collect();
        w2.compact().unwrap();
        drop(w2);
        for (p, bytes) in &saved {
            std::fs::write(p, bytes).unwrap();
        }
        let r = IndexReader::open(dir2.path()).unwrap();
        assert_eq!(r.len(), 30, "the old segments are intact");
        assert_eq!(r.items(), &want_items[..30]);
        let w3 = IndexWriter::open(dir2.path()).unwrap();
        assert_eq!(w3.meta().segments.len(), 10);
        let names: std::collections::HashSet<String> =
            std::fs::read_dir(dir2.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        assert_eq!(names.len(), 2 * 10 + 2, "the merge's unreferenced files were removed: {names:?}");
    }

    /// An index that keeps local features: every item's come back by ordinal after reopening and
    /// after merges; adding without them (or to an index that keeps none) is refused.
    #[test]
    fn local_features_are_kept_per_item_and_survive_merges() {
        let dir = tempfile::tempdir().unwrap();
        let d = 4;
        let lf = LocalFeaturesMeta { spec: "rerank(xfeat;k=100)".into(), dim: 3 };
        let feat = |i: usize| StoredFeatures {
            xy: (0..2 * (i % 4)).map(|t| (i * 10 + t) as f32).collect(),
            scales: (0..i % 4).map(|t| 0.5 + t as f32).collect(),
            codes: (0..3 * (i % 4)).map(|t| ((i + t) % 100) as i8).collect(),
        };
        let mut w = IndexWriter::open_or_create_with(dir.path(), "Flat", Metric::L2, d, model(), Some(lf.clone())).unwrap();
        let (v, m) = batch(0, 3, d);
        assert!(w.add(v.view(), &m).unwrap_err().to_string().contains("stores local features"));
        for b in 0..40 {
            let (v, m) = batch(b * 3, 3, d);
            let f: Vec<StoredFeatures> = (b * 3..b * 3 + 3).map(feat).collect();
            w.add_with(v.view(), &m, Some(&f)).unwrap();
        }
        assert!(w.meta().segments.len() <= MAX_SEGMENTS);
        let r = IndexReader::open(dir.path()).unwrap();
        for i in 0..120 {
            assert_eq!(r.local_features(i).unwrap().to_owned(), feat(i), "item {i}");
        }
        assert!(r.local_features(120).is_none());
        w.compact().unwrap();
        let r = IndexReader::open(dir.path()).unwrap();
        assert_eq!(r.local_features(77).unwrap().to_owned(), feat(77));
        drop(w);
        let other = LocalFeaturesMeta { spec: "rerank(xfeat;k=100;n=2048)".into(), dim: 3 };
        assert!(IndexWriter::open_or_create_with(dir.path(), "Flat", Metric::L2, d, model(), Some(other)).is_err());
        let plain = tempfile::tempdir().unwrap();
        let mut w = IndexWriter::open_or_create(plain.path(), "Flat", Metric::L2, d, model()).unwrap();
        let (v, m) = batch(0, 1, d);
        assert!(w.add_with(v.view(), &m, Some(&[feat(1)])).unwrap_err().to_string().contains("stores no local features"));
        w.add(v.view(), &m).unwrap();
        assert!(IndexReader::open(plain.path()).unwrap().local_features(0).is_none());
    }

    #[test]
    fn format_1_directories_are_read() {
        let dir = tempfile::tempdir().unwrap();
        let d = 4;
        let mut w = IndexWriter::open_or_create(dir.path(), "Flat", Metric::L2, d, model()).unwrap();
        let (v, m) = batch(0, 5, d);
        w.add(v.view(), &m).unwrap();
        drop(w);
        // Rewrite meta.json as format 1 wrote it: version 1, an ids file per segment, "heading".
        let mut j: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join(META_FILE)).unwrap()).unwrap();
        j["format_version"] = 1.into();
        let ids = segfile::write(&dir.path().join("seg-000001.ids"), *b"IDS8", 1, 5, &[0u8; 40]).unwrap();
        j["segments"][0]["ids"] = serde_json::json!({"file": "seg-000001.ids", "bytes": segfile::HEADER_LEN as u64 + ids.payload_len, "crc32": ids.crc32});
        std::fs::write(dir.path().join(META_FILE), serde_json::to_vec(&j).unwrap()).unwrap();
        let r = IndexReader::open(dir.path()).unwrap();
        assert_eq!(r.len(), 5);
        assert_eq!(r.items()[2].heading_deg, m[2].heading_deg);
        // Appending keeps the old ids file referenced (it is not a leftover) and writes format 2.
        let mut w = IndexWriter::open(dir.path()).unwrap();
        assert!(dir.path().join("seg-000001.ids").exists());
        let (v2, m2) = batch(5, 2, d);
        w.add(v2.view(), &m2).unwrap();
        assert_eq!(w.meta().format_version, META_VERSION);
        assert_eq!(IndexReader::open(dir.path()).unwrap().len(), 7);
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
