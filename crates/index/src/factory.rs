//! FAISS-style factory strings: one short name says what an index is and how it was built.
//!
//! The name travels in `meta.json` and benchmark tables, so it must parse back to exactly the
//! same structure (`to_string` of a parsed spec is the canonical form). Grammar:
//!
//! ```text
//! [OPQ<m>,] ( Flat | FlatF16 | PQ<m>[+R] | IVF<nlist>,Flat | IVF<nlist>,PQ<m>[+R] )
//! ```
//!
//! `+R` re-ranks a PQ shortlist with exact scores from stored full vectors. OPQ applies only to
//! PQ codecs.

use anyhow::{bail, Context, Result};
use std::fmt;
use std::str::FromStr;

/// How vectors (or, under IVF, list members) are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Codec {
    Flat,
    FlatF16,
    Pq { m: usize },
}

/// A parsed factory string.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct IndexSpec {
    /// OPQ rotation trained for this many sub-spaces.
    pub opq: Option<usize>,
    /// Coarse quantiser size (number of inverted lists).
    pub ivf: Option<usize>,
    pub codec: Codec,
    /// Exact re-ranking from stored full vectors.
    pub refine: bool,
}

impl IndexSpec {
    pub const FLAT: IndexSpec = IndexSpec { opq: None, ivf: None, codec: Codec::Flat, refine: false };

    /// PQ sub-quantiser count, if the codec is PQ.
    pub fn pq_m(&self) -> Option<usize> {
        match self.codec {
            Codec::Pq { m } => Some(m),
            _ => None,
        }
    }

    /// Checks the spec against a vector dimension (sub-quantisers must divide it).
    pub fn check_dim(&self, d: usize) -> Result<()> {
        for (what, m) in [("OPQ", self.opq), ("PQ", self.pq_m())] {
            if let Some(m) = m {
                if !d.is_multiple_of(m) {
                    bail!("{self}: {what}{m} needs a dimension divisible by {m}, got {d}");
                }
            }
        }
        Ok(())
    }
}

fn number(s: &str, prefix: &str, whole: &str) -> Result<usize> {
    let n: usize = s[prefix.len()..].parse().with_context(|| format!("factory {whole:?}: bad number in {s:?}"))?;
    if n == 0 {
        bail!("factory {whole:?}: {s} must be positive");
    }
    Ok(n)
}

impl FromStr for IndexSpec {
    type Err = anyhow::Error;

    fn from_str(whole: &str) -> Result<Self> {
        let parts: Vec<&str> = whole.split(',').map(str::trim).collect();
        let mut rest = &parts[..];
        let mut spec = IndexSpec::FLAT;
        if let Some(p) = rest.first().filter(|p| p.starts_with("OPQ")) {
            spec.opq = Some(number(p, "OPQ", whole)?);
            rest = &rest[1..];
        }
        if let Some(p) = rest.first().filter(|p| p.starts_with("IVF")) {
            spec.ivf = Some(number(p, "IVF", whole)?);
            rest = &rest[1..];
        }
        let [codec] = rest else {
            bail!("factory {whole:?}: expected [OPQm,][IVFn,] followed by one of Flat, FlatF16, PQm[+R]");
        };
        let (codec, refine) = match codec.strip_suffix("+R") {
            Some(c) => (c, true),
            None => (*codec, false),
        };
        spec.refine = refine;
        spec.codec = match codec {
            "Flat" => Codec::Flat,
            "FlatF16" => Codec::FlatF16,
            c if c.starts_with("PQ") => Codec::Pq { m: number(c, "PQ", whole)? },
            c => bail!("factory {whole:?}: unknown codec {c:?}"),
        };
        if refine && spec.pq_m().is_none() {
            bail!("factory {whole:?}: +R (exact re-ranking) applies only to PQ codes");
        }
        if spec.opq.is_some() && spec.pq_m().is_none() {
            bail!("factory {whole:?}: OPQ applies only to PQ codes");
        }
        if spec.ivf.is_some() && spec.codec == Codec::FlatF16 {
            bail!("factory {whole:?}: IVF lists hold f32 (Flat) or PQ codes, not FlatF16");
        }
        Ok(spec)
    }
}

impl fmt::Display for IndexSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(m) = self.opq {
            write!(f, "OPQ{m},")?;
        }
        if let Some(n) = self.ivf {
            write!(f, "IVF{n},")?;
        }
        match self.codec {
            Codec::Flat => f.write_str("Flat")?,
            Codec::FlatF16 => f.write_str("FlatF16")?,
            Codec::Pq { m } => write!(f, "PQ{m}")?,
        }
        if self.refine {
            f.write_str("+R")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips() {
        for s in ["Flat", "FlatF16", "PQ64", "PQ16+R", "IVF1024,Flat", "IVF1024,PQ64", "IVF4096,PQ32+R", "OPQ64,IVF1024,PQ64", "OPQ32,PQ32+R"] {
            let spec: IndexSpec = s.parse().unwrap();
            assert_eq!(spec.to_string(), s);
        }
        let s: IndexSpec = " IVF4096 , PQ32+R ".parse().unwrap();
        assert_eq!(s, IndexSpec { opq: None, ivf: Some(4096), codec: Codec::Pq { m: 32 }, refine: true });
    }

    #[test]
    fn rejects_malformed() {
        for s in ["", "Flat+R", "IVF,Flat", "IVF0,Flat", "PQ", "PQx", "OPQ64,Flat", "IVF16,FlatF16", "Flat,Flat", "HNSW32", "IVF16"] {
            assert!(s.parse::<IndexSpec>().is_err(), "{s:?} should not parse");
        }
        let spec: IndexSpec = "PQ64".parse().unwrap();
        assert!(spec.check_dim(100).is_err());
        assert!(spec.check_dim(128).is_ok());
    }
}
