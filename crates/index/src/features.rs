//! Per-image local features stored beside the vectors, for geometric re-ranking.
//!
//! Re-ranking matches a query's local features to each shortlisted database image's, so the
//! index keeps them: per image, keypoint positions (f32 pixels), one scale per feature and 8-bit
//! codes (`x ~ code * scale`, the format `vpr_verify` matches). A 1024-keypoint XFeat image
//! takes 76 kB. They live in one file per segment, memory-mapped like the vectors; the index
//! knows nothing of what made them (the record in `meta.json` names it).
//!
//! Payload: `total u64 | offsets (count + 1) x u64 | xy total x 2 f32 | scales total f32 |
//! codes total x dim i8`, where image `i` owns features `offsets[i]..offsets[i + 1]`.

use anyhow::{ensure, Result};
use std::sync::Arc;

use crate::segfile::SegFile;

pub const KIND_FEATURES: [u8; 4] = *b"LF08";

/// One image's local features, owned (as written).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StoredFeatures {
    /// n x 2 positions, row-major.
    pub xy: Vec<f32>,
    /// n scales.
    pub scales: Vec<f32>,
    /// n x dim codes, row-major.
    pub codes: Vec<i8>,
}

impl StoredFeatures {
    pub fn len(&self) -> usize {
        self.scales.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scales.is_empty()
    }

    /// Bytes this image takes on disk.
    pub fn bytes(&self) -> usize {
        8 + self.xy.len() * 4 + self.scales.len() * 4 + self.codes.len()
    }
}

/// One image's features, borrowed from a mapped file.
#[derive(Clone, Copy, Debug)]
pub struct FeaturesRef<'a> {
    pub xy: &'a [f32],
    pub scales: &'a [f32],
    pub codes: &'a [i8],
}

impl FeaturesRef<'_> {
    pub fn to_owned(&self) -> StoredFeatures {
        StoredFeatures { xy: self.xy.to_vec(), scales: self.scales.to_vec(), codes: self.codes.to_vec() }
    }
}

fn check(items: &[&StoredFeatures], dim: usize) -> Result<()> {
    for (i, f) in items.iter().enumerate() {
        let n = f.scales.len();
        ensure!(f.xy.len() == 2 * n && f.codes.len() == dim * n, "stored features of item {i}: {n} scales, {} positions, {} codes for dimension {dim}", f.xy.len(), f.codes.len());
        ensure!(f.xy.iter().chain(&f.scales).all(|v| v.is_finite()), "stored features of item {i}: non-finite value");
    }
    Ok(())
}

/// The payload of a feature file holding `items` (in order) of descriptor dimension `dim`.
pub fn encode(items: &[&StoredFeatures], dim: usize) -> Result<Vec<u8>> {
    check(items, dim)?;
    let total: usize = items.iter().map(|f| f.len()).sum();
    let mut out = Vec::with_capacity(8 * (items.len() + 2) + total * (12 + dim));
    out.extend_from_slice(&(total as u64).to_le_bytes());
    let mut off = 0u64;
    out.extend_from_slice(&off.to_le_bytes());
    for f in items {
        off += f.len() as u64;
        out.extend_from_slice(&off.to_le_bytes());
    }
    for f in items {
        out.extend(f.xy.iter().flat_map(|v| v.to_le_bytes()));
    }
    for f in items {
        out.extend(f.scales.iter().flat_map(|v| v.to_le_bytes()));
    }
    for f in items {
        out.extend(f.codes.iter().map(|&c| c as u8));
    }
    Ok(out)
}

/// A mapped, validated feature file.
#[derive(Clone)]
pub struct FeatureFile {
    file: Arc<SegFile>,
    count: usize,
    dim: usize,
    total: usize,
}

impl FeatureFile {
    /// Checks the layout (section sizes, monotone offsets) of a verified segment file.
    pub fn new(file: Arc<SegFile>) -> Result<FeatureFile> {
        let (count, dim) = (file.header.count as usize, file.header.dims as usize);
        let p = file.payload();
        ensure!(p.len() >= 8, "{}: feature file without a header", file.path.display());
        let total = u64::from_le_bytes(p[..8].try_into().expect("8 bytes")) as usize;
        let want = 8 + 8 * (count + 1) + total * 12 + total * dim;
        ensure!(p.len() == want, "{}: {} payload bytes, the layout needs {want}", file.path.display(), p.len());
        let f = FeatureFile { file, count, dim, total };
        let offs = f.offsets();
        ensure!(offs.first() == Some(&0) && offs.last() == Some(&(total as u64)) && offs.windows(2).all(|w| w[0] <= w[1]), "{}: bad feature offsets", f.file.path.display());
        Ok(f)
    }

    pub fn len(&self) -> usize {
        self.count
    }

    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    fn offsets(&self) -> &[u64] {
        let p = &self.file.payload()[8..8 + 8 * (self.count + 1)];
        // SAFETY: the payload starts 8-byte aligned in the map (40-byte header) and the offsets
        // section starts 8 bytes in; u64 accepts any bit pattern; the length was checked.
        let (pre, mid, post) = unsafe { p.align_to::<u64>() };
        debug_assert!(pre.is_empty() && post.is_empty());
        mid
    }

    fn f32s(&self, start: usize, n: usize) -> &[f32] {
        let p = &self.file.payload()[start..start + 4 * n];
        // SAFETY: every f32 section starts at a multiple of 4 bytes from an 8-aligned payload.
        let (pre, mid, _) = unsafe { p.align_to::<f32>() };
        debug_assert!(pre.is_empty());
        mid
    }

    /// Image `i`'s features.
    pub fn get(&self, i: usize) -> Option<FeaturesRef<'_>> {
        if i >= self.count {
            return None;
        }
        let offs = self.offsets();
        let (a, b) = (offs[i] as usize, offs[i + 1] as usize);
        let xy0 = 8 + 8 * (self.count + 1);
        let sc0 = xy0 + 8 * self.total;
        let cd0 = sc0 + 4 * self.total;
        let xy = &self.f32s(xy0, 2 * self.total)[2 * a..2 * b];
        let scales = &self.f32s(sc0, self.total)[a..b];
        let codes = &self.file.payload()[cd0 + a * self.dim..cd0 + b * self.dim];
        // SAFETY: i8 and u8 have the same layout.
        let codes = unsafe { std::slice::from_raw_parts(codes.as_ptr().cast::<i8>(), codes.len()) };
        Some(FeaturesRef { xy, scales, codes })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_through_a_segment_file() {
        let d = tempfile::tempdir().unwrap();
        let a = StoredFeatures { xy: vec![1.0, 2.0, 3.0, 4.0], scales: vec![0.5, 0.25], codes: vec![1, -2, 3, -4, 5, -6] };
        let b = StoredFeatures::default();
        let c = StoredFeatures { xy: vec![9.0, 8.0], scales: vec![2.0], codes: vec![127, -127, 0] };
        let payload = encode(&[&a, &b, &c], 3).unwrap();
        let path = d.path().join("x.lf");
        crate::segfile::write(&path, KIND_FEATURES, 3, 3, &payload).unwrap();
        let f = FeatureFile::new(Arc::new(SegFile::open(&path, KIND_FEATURES).unwrap())).unwrap();
        assert_eq!(f.get(0).unwrap().to_owned(), a);
        assert_eq!(f.get(1).unwrap().to_owned(), b);
        assert_eq!(f.get(2).unwrap().to_owned(), c);
        assert!(f.get(3).is_none());
        assert_eq!(a.bytes(), 8 + 16 + 8 + 6);
        assert!(encode(&[&StoredFeatures { xy: vec![1.0], scales: vec![1.0], codes: vec![1, 2, 3] }], 3).is_err(), "one position for one feature");
    }
}
