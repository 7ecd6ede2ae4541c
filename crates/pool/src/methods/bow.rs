//! Bag of visual words (Sivic & Zisserman 2003): a histogram of hard word
//! assignments, TF-IDF weighted.
//!
//! * term frequency: `tf_k = n_k / N`, the fraction of the image's `N`
//!   descriptors assigned to word `k`;
//! * inverse document frequency, learned on the database ([`Idf::fit`]):
//!   `idf_k = ln(D / D_k)`, where `D` images were seen and `D_k` of them
//!   contain word `k`. Words that never occur in the database get weight 0
//!   (they cannot produce a match);
//! * the weighted histogram `tf_k · idf_k` is L2-normalised, so the dot
//!   product of two descriptors is the usual TF-IDF cosine similarity.

use serde::{Deserialize, Serialize};

use crate::error::{shape_err, PoolError, Result};
use vpr_linalg::Codebook;
use crate::local::{l2_normalize, LocalFeatures};

/// Inverse document frequencies of a `K`-word vocabulary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Idf {
    /// `idf_k` per word.
    pub weights: Vec<f32>,
    /// Number of database images it was learned from.
    pub n_docs: usize,
}

impl Idf {
    /// Learns IDF weights from the word assignments of every database image
    /// (one slice of word indices per image, e.g. from
    /// [`Codebook::assign`]).
    pub fn fit<'a, I>(docs: I, k: usize) -> Result<Idf>
    where
        I: IntoIterator<Item = &'a [u32]>,
    {
        if k == 0 {
            return Err(PoolError::InvalidArgument("IDF needs k >= 1 words".into()));
        }
        let mut df = vec![0u64; k];
        let mut seen = vec![usize::MAX; k];
        let mut n_docs = 0usize;
        for (doc_id, words) in docs.into_iter().enumerate() {
            n_docs += 1;
            for &w in words {
                let w = w as usize;
                if w >= k {
                    return Err(PoolError::InvalidArgument(format!("word index {w} out of range for k = {k}")));
                }
                if seen[w] != doc_id {
                    seen[w] = doc_id;
                    df[w] += 1;
                }
            }
        }
        if n_docs == 0 {
            return Err(PoolError::InvalidArgument("IDF needs at least one document".into()));
        }
        let weights = df
            .iter()
            .map(|&d| if d == 0 { 0.0 } else { (n_docs as f64 / d as f64).ln() as f32 })
            .collect();
        Ok(Idf { weights, n_docs })
    }

    /// Vocabulary size.
    pub fn k(&self) -> usize {
        self.weights.len()
    }
}

/// Counts of each word index in `words` (length `k`).
pub fn word_histogram(words: &[u32], k: usize) -> Result<Vec<f32>> {
    let mut h = vec![0f32; k];
    for &w in words {
        let slot = h
            .get_mut(w as usize)
            .ok_or_else(|| PoolError::InvalidArgument(format!("word index {w} out of range for k = {k}")))?;
        *slot += 1.0;
    }
    Ok(h)
}

/// BoW descriptor of `f`: term frequencies, weighted by `idf` when given,
/// L2-normalised (zero vector for an empty feature set).
pub fn bow(f: &LocalFeatures, codebook: &Codebook, idf: Option<&Idf>) -> Result<Vec<f32>> {
    crate::local::validate(f)?;
    let k = codebook.k();
    if let Some(idf) = idf {
        if idf.k() != k {
            return Err(shape_err("bow idf", format!("{k} weights (codebook size)"), idf.k()));
        }
    }
    if f.is_empty() {
        return Ok(vec![0.0; k]);
    }
    let words = codebook.assign(f.desc.view())?;
    let mut h = word_histogram(&words, k)?;
    let n = f.len() as f32;
    h.iter_mut().for_each(|v| *v /= n);
    if let Some(idf) = idf {
        h.iter_mut().zip(&idf.weights).for_each(|(v, w)| *v *= w);
    }
    l2_normalize(&mut h);
    Ok(h)
}
