//! Checksummed, immutable files: the unit of storage in an index directory.
//!
//! Every file the store writes (vectors, item metadata, serialised indexes) is one header
//! followed by one payload. The header records what the file is (kind), the format version, the
//! shape (dims x count), the exact payload length and a CRC-32 of the payload, so a truncated or
//! corrupted file is detected on open and reported by name instead of yielding wrong neighbours.
//! Files are written once, atomically, and read through a memory map.
//!
//! Layout (little-endian; 40 bytes, so the payload is 8-byte aligned in the map):
//! `magic "VPRSEG\0\0" | kind [4] | version u32 | dims u32 | crc32 u32 | count u64 | payload_len u64 | payload`

use anyhow::{bail, ensure, Context, Result};
use memmap2::Mmap;
use std::fs::File;
use std::path::{Path, PathBuf};

pub const MAGIC: &[u8; 8] = b"VPRSEG\0\0";
pub const VERSION: u32 = 1;
pub const HEADER_LEN: usize = 40;

/// Fixed-size file header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    pub kind: [u8; 4],
    pub version: u32,
    /// Values per item (vector dimension; 0 for opaque payloads).
    pub dims: u32,
    /// CRC-32 (IEEE) of the payload.
    pub crc32: u32,
    /// Items in the file.
    pub count: u64,
    pub payload_len: u64,
}

impl Header {
    fn to_bytes(self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[..8].copy_from_slice(MAGIC);
        b[8..12].copy_from_slice(&self.kind);
        b[12..16].copy_from_slice(&self.version.to_le_bytes());
        b[16..20].copy_from_slice(&self.dims.to_le_bytes());
        b[20..24].copy_from_slice(&self.crc32.to_le_bytes());
        b[24..32].copy_from_slice(&self.count.to_le_bytes());
        b[32..40].copy_from_slice(&self.payload_len.to_le_bytes());
        b
    }

    fn parse(b: &[u8], path: &Path) -> Result<Header> {
        ensure!(b.len() >= HEADER_LEN, "{}: truncated segment file ({} bytes, header needs {HEADER_LEN})", path.display(), b.len());
        ensure!(&b[..8] == MAGIC, "{}: not a vpr segment file (bad magic)", path.display());
        let u32_at = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
        let u64_at = |i: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[i..i + 8]);
            u64::from_le_bytes(a)
        };
        let mut kind = [0u8; 4];
        kind.copy_from_slice(&b[8..12]);
        Ok(Header { kind, version: u32_at(12), dims: u32_at(16), crc32: u32_at(20), count: u64_at(24), payload_len: u64_at(32) })
    }
}

/// Writes `payload` as a segment file of `kind` atomically; returns the header written.
pub fn write(path: &Path, kind: [u8; 4], dims: u32, count: u64, payload: &[u8]) -> Result<Header> {
    let header = Header { kind, version: VERSION, dims, crc32: crc32fast::hash(payload), count, payload_len: payload.len() as u64 };
    let mut bytes = Vec::with_capacity(HEADER_LEN + payload.len());
    bytes.extend_from_slice(&header.to_bytes());
    bytes.extend_from_slice(payload);
    vpr_data::write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))?;
    Ok(header)
}

/// Writes a segment file whose payload is the concatenation of `parts`, streaming (merging
/// segments of a city must not build gigabytes in memory); atomic like [`write`].
pub fn write_parts(path: &Path, kind: [u8; 4], dims: u32, count: u64, parts: &[&[u8]]) -> Result<Header> {
    let mut crc = crc32fast::Hasher::new();
    let mut len = 0u64;
    for p in parts {
        crc.update(p);
        len += p.len() as u64;
    }
    let header = Header { kind, version: VERSION, dims, crc32: crc.finalize(), count, payload_len: len };
    vpr_data::write_atomic_with(path, true, |w| {
        w.write_all(&header.to_bytes())?;
        for p in parts {
            w.write_all(p)?;
        }
        Ok(())
    })
    .with_context(|| format!("writing {}", path.display()))?;
    Ok(header)
}

/// A verified, memory-mapped segment file.
pub struct SegFile {
    pub path: PathBuf,
    pub header: Header,
    map: Mmap,
}

impl SegFile {
    /// Maps `path` and checks magic, kind, version, exact length and checksum.
    pub fn open(path: &Path, kind: [u8; 4]) -> Result<SegFile> {
        let file = File::open(path).with_context(|| format!("opening segment file {}", path.display()))?;
        // SAFETY: segment files are immutable once written (written to a temporary name and
        // renamed into place), so the mapping is not modified underneath us by this crate.
        let map = unsafe { Mmap::map(&file) }.with_context(|| format!("mapping {}", path.display()))?;
        let header = Header::parse(&map, path)?;
        if header.kind != kind {
            bail!("{}: segment kind {:?}, expected {:?}", path.display(), String::from_utf8_lossy(&header.kind), String::from_utf8_lossy(&kind));
        }
        ensure!(header.version == VERSION, "{}: segment format version {} is not supported (expected {VERSION})", path.display(), header.version);
        // A damaged header may claim any length: checked, not wrapped (a fuzz finding).
        let Some(want) = (HEADER_LEN as u64).checked_add(header.payload_len) else {
            bail!("{}: the header claims a payload of {} bytes, more than any file holds", path.display(), header.payload_len);
        };
        if map.len() as u64 != want {
            bail!("{}: truncated or padded segment file: {} bytes, header says {want}", path.display(), map.len());
        }
        let crc = crc32fast::hash(&map[HEADER_LEN..]);
        if crc != header.crc32 {
            bail!("{}: checksum mismatch (crc32 {crc:08x}, header says {:08x}): the file is corrupted", path.display(), header.crc32);
        }
        Ok(SegFile { path: path.to_path_buf(), header, map })
    }

    pub fn payload(&self) -> &[u8] {
        &self.map[HEADER_LEN..]
    }

    /// The payload as little-endian f32 values, zero-copy from the map.
    pub fn f32s(&self) -> Result<&[f32]> {
        self.typed::<f32>()
    }

    /// The payload as little-endian u16 values (f16 bits).
    pub fn u16s(&self) -> Result<&[u16]> {
        self.typed::<u16>()
    }

    fn typed<T: Plain>(&self) -> Result<&[T]> {
        let p = self.payload();
        ensure!(p.len().is_multiple_of(std::mem::size_of::<T>()), "{}: payload length {} is not a multiple of {}", self.path.display(), p.len(), std::mem::size_of::<T>());
        // SAFETY: T is a plain number type (every bit pattern valid); align_to only yields the
        // aligned middle, and we require the prefix and suffix to be empty.
        let (pre, mid, post) = unsafe { p.align_to::<T>() };
        ensure!(pre.is_empty() && post.is_empty(), "{}: payload is misaligned", self.path.display());
        Ok(mid)
    }
}

/// Number types that may be viewed directly from little-endian file bytes.
trait Plain: Copy {}
impl Plain for f32 {}
impl Plain for u16 {}

#[cfg(not(target_endian = "little"))]
compile_error!("segment files are read zero-copy and assume a little-endian machine");

/// Little-endian bytes of a slice of numbers.
pub fn le_bytes_f32(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub fn le_bytes_u16(v: &[u16]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[cfg(test)]
mod tests {
    /// The `index_store` fuzz target's finding: a header claiming a payload of ~2^64 bytes
    /// overflowed the length check; now it is an error naming the file.
    #[test]
    fn fuzz_finding_a_huge_payload_length_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("seg-000001.items");
        std::fs::write(&path, include_bytes!("../tests/fuzz-regressions/segment-payload-length-overflow.bin")).unwrap();
        let err = format!("{:#}", super::SegFile::open(&path, *b"ITEM").err().unwrap());
        assert!(err.contains("seg-000001.items") && err.contains("claims a payload"), "{err}");
    }
}
