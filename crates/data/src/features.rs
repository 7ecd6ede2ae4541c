//! Local features as `.npz` (numpy-readable): the one layout `vpr features` writes, the
//! evaluation cache stores and the benchmarks write.
//!
//! Members: `descriptors` (N, D) f32, `xy` (N, 2) f32, `scale` (N,) f32, `score` (N,) f32,
//! `image_size` (2,) i64 (width, height).

use std::io::{Cursor, Read};
use std::path::Path;

use ndarray::Array2;
use vpr_core::LocalFeatures;

use crate::npy::{from_bytes, to_bytes, write_npz};

/// The `.npz` members of `f`.
pub fn to_npz(f: &LocalFeatures) -> Vec<(&'static str, Vec<u8>)> {
    let (n, d) = f.desc.dim();
    let desc: Vec<f32> = f.desc.iter().copied().collect();
    let xy: Vec<f32> = f.xy.iter().copied().collect();
    vec![
        ("descriptors", to_bytes(&[n, d], &desc)),
        ("xy", to_bytes(&[n, 2], &xy)),
        ("scale", to_bytes(&[n], &f.scale)),
        ("score", to_bytes(&[n], &f.score)),
        ("image_size", to_bytes(&[2], &[f.image_size.0 as i64, f.image_size.1 as i64])),
    ]
}

/// Writes `f` as an `.npz` file (atomically).
pub fn write(path: &Path, f: &LocalFeatures) -> std::io::Result<()> {
    write_npz(path, &to_npz(f))
}

/// Parses `.npz` bytes written by [`to_npz`]; None when anything is missing or inconsistent.
pub fn from_npz_bytes(bytes: &[u8]) -> Option<LocalFeatures> {
    let mut z = zip::ZipArchive::new(Cursor::new(bytes)).ok()?;
    let mut member = |name: &str| -> Option<Vec<u8>> {
        let mut m = z.by_name(&format!("{name}.npy")).ok()?;
        let mut b = Vec::new();
        m.read_to_end(&mut b).ok()?;
        Some(b)
    };
    let (ds, desc) = from_bytes::<f32>(&member("descriptors")?).ok()?;
    let (xs, xy) = from_bytes::<f32>(&member("xy")?).ok()?;
    let (_, scale) = from_bytes::<f32>(&member("scale")?).ok()?;
    let (_, score) = from_bytes::<f32>(&member("score")?).ok()?;
    let (_, size) = from_bytes::<i64>(&member("image_size")?).ok()?;
    if ds.len() != 2 || xs != [ds[0], 2] || size.len() != 2 || size.iter().any(|&s| s <= 0 || s > u32::MAX as i64) {
        return None;
    }
    let f = LocalFeatures {
        desc: Array2::from_shape_vec((ds[0], ds[1]), desc).ok()?,
        xy: Array2::from_shape_vec((xs[0], 2), xy).ok()?,
        scale,
        score,
        image_size: (size[0] as u32, size[1] as u32),
    };
    f.validate().ok()?;
    Some(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let f = LocalFeatures {
            desc: Array2::from_shape_fn((3, 4), |(i, j)| (i * 4 + j) as f32),
            xy: Array2::from_shape_fn((3, 2), |(i, j)| (i + j) as f32),
            scale: vec![16.0; 3],
            score: vec![3.0, 2.0, 1.0],
            image_size: (64, 32),
        };
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("f.npz");
        write(&p, &f).unwrap();
        let g = from_npz_bytes(&std::fs::read(&p).unwrap()).unwrap();
        assert_eq!((g.desc, g.xy, g.scale, g.score, g.image_size), (f.desc, f.xy, f.scale, f.score, f.image_size));
        assert!(from_npz_bytes(b"not a zip").is_none());
    }
}
