//! A reader for the MATLAB 5 / 7 MAT-file format (the default of MATLAB's `save` and of
//! scipy's `savemat`), enough for ground-truth files: numeric arrays (any storage type, real
//! part), char arrays, cells and structs, compressed or not. Sparse matrices, objects and
//! function handles are returned as [`MatValue::Unsupported`]; big-endian files and v7.3
//! (HDF5) files are refused with that reason.
//!
//! Every length is checked against the bytes that hold it before anything is allocated, and
//! decompression is bounded, so a damaged file is an error, never a panic or a huge allocation.

use std::io::Read;

/// One MATLAB value. Arrays are column-major, as MATLAB stores them.
#[derive(Debug, Clone, PartialEq)]
pub enum MatValue {
    Numeric { dims: Vec<usize>, data: Vec<f64> },
    Char { dims: Vec<usize>, chars: Vec<char> },
    Cell { dims: Vec<usize>, items: Vec<MatValue> },
    /// `items[e][f]` is field `fields[f]` of element `e`.
    Struct { dims: Vec<usize>, fields: Vec<String>, items: Vec<Vec<MatValue>> },
    /// An empty placeholder (an empty cell entry is written as a zero-length matrix).
    Empty,
    /// A class this reader does not decode (MATLAB class number).
    Unsupported(u8),
}

impl MatValue {
    /// A row or column char array as a string.
    pub fn as_string(&self) -> Option<String> {
        match self {
            MatValue::Char { chars, .. } => Some(chars.iter().collect()),
            _ => None,
        }
    }

    /// Field `name` of a 1x1 struct.
    pub fn field(&self, name: &str) -> Option<&MatValue> {
        match self {
            MatValue::Struct { fields, items, .. } if items.len() == 1 => fields.iter().position(|f| f == name).map(|i| &items[0][i]),
            _ => None,
        }
    }

    /// The single number of a 1x1 numeric array.
    pub fn as_scalar(&self) -> Option<f64> {
        match self {
            MatValue::Numeric { data, .. } if data.len() == 1 => Some(data[0]),
            _ => None,
        }
    }
}

const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;
const MI_UTF8: u32 = 16;
const MI_UTF16: u32 = 17;
const MI_UTF32: u32 = 18;

/// Most bytes one compressed variable may inflate to (ground-truth files are megabytes; this
/// bounds what a crafted file can make the reader allocate).
const MAX_INFLATED: u64 = 1 << 30;
/// Deepest nesting of cells and structs read.
const MAX_DEPTH: usize = 32;

/// The variables of a MAT-file, in file order.
pub fn read(bytes: &[u8]) -> Result<Vec<(String, MatValue)>, String> {
    if bytes.len() < 128 {
        return Err("too short for a MAT-file header (128 bytes)".into());
    }
    if bytes.starts_with(b"MATLAB 7.3") || bytes[..128].windows(4).any(|w| w == b"HDF5") {
        return Err("a MATLAB v7.3 (HDF5) file; save it with `save -v7` (or scipy.io.savemat) to read it here".into());
    }
    match &bytes[126..128] {
        b"IM" => {}
        b"MI" => return Err("a big-endian MAT-file, which this reader does not read".into()),
        _ => return Err("not a MATLAB 5/7 MAT-file (no endian indicator at byte 126)".into()),
    }
    let mut out = Vec::new();
    let mut pos = 128;
    while pos + 8 <= bytes.len() {
        let (ty, data, next) = element(bytes, pos)?;
        pos = next;
        let (name, value) = match ty {
            MI_COMPRESSED => {
                let mut inflated = Vec::new();
                flate2::read::ZlibDecoder::new(data)
                    .take(MAX_INFLATED)
                    .read_to_end(&mut inflated)
                    .map_err(|e| format!("compressed variable at byte {}: {e}", pos - data.len() - 8))?;
                let (ty, inner, _) = element(&inflated, 0)?;
                if ty != MI_MATRIX {
                    continue;
                }
                matrix(inner, 0)?
            }
            MI_MATRIX => matrix(data, 0)?,
            _ => continue,
        };
        out.push((name, value));
    }
    Ok(out)
}

fn u32_at(b: &[u8], at: usize) -> Result<u32, String> {
    b.get(at..at + 4).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]])).ok_or_else(|| format!("truncated at byte {at}"))
}

/// The data element at `pos`: its type, its bytes and where the next element starts.
fn element(b: &[u8], pos: usize) -> Result<(u32, &[u8], usize), String> {
    let first = u32_at(b, pos)?;
    if first >> 16 != 0 {
        // Small data element: type and length in one word, up to 4 bytes of data after it.
        let (ty, n) = (first & 0xffff, (first >> 16) as usize);
        if n > 4 {
            return Err(format!("bad small data element at byte {pos}"));
        }
        let data = b.get(pos + 4..pos + 4 + n).ok_or_else(|| format!("truncated at byte {pos}"))?;
        return Ok((ty, data, pos + 8));
    }
    let n = u32_at(b, pos + 4)? as usize;
    let end = pos.checked_add(8 + n).filter(|&e| e <= b.len()).ok_or_else(|| format!("element at byte {pos} claims {n} bytes, past the end of the data"))?;
    // Compressed elements are not padded; every other one is padded to 8 bytes.
    let next = if first == MI_COMPRESSED { end } else { (end + 7) & !7 };
    Ok((first, &b[pos + 8..end], next))
}

fn numbers(ty: u32, d: &[u8]) -> Result<Vec<f64>, String> {
    macro_rules! conv {
        ($t:ty, $n:expr) => {
            d.chunks_exact($n).map(|c| <$t>::from_le_bytes(c.try_into().unwrap()) as f64).collect()
        };
    }
    Ok(match ty {
        MI_INT8 => d.iter().map(|&x| x as i8 as f64).collect(),
        MI_UINT8 => d.iter().map(|&x| x as f64).collect(),
        MI_INT16 => conv!(i16, 2),
        MI_UINT16 => conv!(u16, 2),
        MI_INT32 => conv!(i32, 4),
        MI_UINT32 => conv!(u32, 4),
        MI_SINGLE => conv!(f32, 4),
        MI_DOUBLE => conv!(f64, 8),
        MI_INT64 => conv!(i64, 8),
        MI_UINT64 => conv!(u64, 8),
        other => return Err(format!("numeric data stored as type {other}")),
    })
}

fn chars(ty: u32, d: &[u8]) -> Result<Vec<char>, String> {
    let from_units = |u: Vec<u32>| u.into_iter().map(|c| char::from_u32(c).unwrap_or('\u{fffd}')).collect();
    Ok(match ty {
        MI_UTF8 => String::from_utf8_lossy(d).chars().collect(),
        MI_INT8 | MI_UINT8 => d.iter().map(|&c| c as char).collect(),
        MI_UTF16 => char::decode_utf16(d.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]]))).map(|c| c.unwrap_or('\u{fffd}')).collect(),
        MI_UINT16 => from_units(d.chunks_exact(2).map(|c| u32::from(u16::from_le_bytes([c[0], c[1]]))).collect()),
        MI_UTF32 | MI_UINT32 | MI_INT32 => from_units(d.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()),
        other => return Err(format!("char data stored as type {other}")),
    })
}

/// One miMATRIX element's contents: its name and value.
fn matrix(d: &[u8], depth: usize) -> Result<(String, MatValue), String> {
    if d.is_empty() {
        return Ok((String::new(), MatValue::Empty));
    }
    if depth > MAX_DEPTH {
        return Err(format!("cells or structs nested deeper than {MAX_DEPTH}"));
    }
    let (_, flags, mut pos) = element(d, 0)?;
    let class = *flags.first().ok_or("array flags missing")?;
    let (ty, dims_b, p) = element(d, pos)?;
    pos = p;
    if ty != MI_INT32 {
        return Err("array dimensions missing".into());
    }
    let dims: Vec<usize> = numbers(MI_INT32, dims_b)?.into_iter().map(|x| x.max(0.0) as usize).collect();
    let count = dims.iter().try_fold(1usize, |a, &x| a.checked_mul(x)).ok_or("array dimensions overflow")?;
    let (_, name_b, p) = element(d, pos)?;
    pos = p;
    let name = String::from_utf8_lossy(name_b).into_owned();
    // Each cell or struct entry is at least an 8-byte tag: refuse counts the bytes cannot hold.
    let room = |per: usize| if count.saturating_mul(per) > d.len() { Err(format!("{name}: {count} entries cannot fit in {} bytes", d.len())) } else { Ok(()) };
    let value = match class {
        1 => {
            room(8)?;
            let mut items = Vec::with_capacity(count);
            for _ in 0..count {
                let (ty, sub, p) = element(d, pos)?;
                pos = p;
                if ty != MI_MATRIX {
                    return Err(format!("{name}: cell entry of type {ty}"));
                }
                items.push(matrix(sub, depth + 1)?.1);
            }
            MatValue::Cell { dims, items }
        }
        2 => {
            let (_, len_b, p) = element(d, pos)?;
            pos = p;
            let len = numbers(MI_INT32, len_b)?.first().copied().unwrap_or(0.0) as usize;
            let (_, names_b, p) = element(d, pos)?;
            pos = p;
            if len == 0 || names_b.len() % len != 0 {
                return Err(format!("{name}: struct field names of {} bytes in fields of {len}", names_b.len()));
            }
            let fields: Vec<String> = names_b.chunks(len).map(|f| String::from_utf8_lossy(f).trim_end_matches('\0').to_string()).collect();
            room(8 * fields.len().max(1))?;
            let mut items = Vec::with_capacity(count);
            for _ in 0..count {
                let mut one = Vec::with_capacity(fields.len());
                for f in &fields {
                    let (ty, sub, p) = element(d, pos)?;
                    pos = p;
                    if ty != MI_MATRIX {
                        return Err(format!("{name}.{f}: field of type {ty}"));
                    }
                    one.push(matrix(sub, depth + 1)?.1);
                }
                items.push(one);
            }
            MatValue::Struct { dims, fields, items }
        }
        4 => {
            let chars = if count == 0 { Vec::new() } else { let (ty, c, _) = element(d, pos)?; chars(ty, c)? };
            MatValue::Char { dims, chars }
        }
        6..=15 => {
            let data = if count == 0 { Vec::new() } else { let (ty, c, _) = element(d, pos)?; numbers(ty, c)? };
            if data.len() != count {
                return Err(format!("{name}: {} numbers for dimensions {dims:?}", data.len()));
            }
            MatValue::Numeric { dims, data }
        }
        other => MatValue::Unsupported(other),
    };
    Ok((name, value))
}
