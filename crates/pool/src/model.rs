//! The trained pipeline as ONE self-describing file: the pipeline string and its parsed form, the
//! backbone and the sha256 of its weights, every learned array (local PCA, codebook, IDF, pooled
//! PCA), the seed and a summary of the training set. A descriptor can therefore never be computed
//! with settings other than those the model was trained with.
//!
//! File layout: `VPRMODEL` (8 bytes) | format version (u32 LE) | safetensors bytes (arrays, with
//! the JSON header under the metadata key `vpr`) | sha256 of everything before it (32 bytes).
//! Written atomically.

use vpr_linalg::kmeans::Codebook;
use crate::local::{l2_normalize, l2_normalize_rows, LocalFeatures};
use crate::methods::{rmac_features, Idf, PoolInput, PoolingMethod, PyramidLayout, SpvpPca, SpvpProjection};
use vpr_linalg::pca::Pca;
use crate::pipeline::{LocalTransform, PipelineSpec, Reduction};
use anyhow::{anyhow, bail, Context, Result};
use ndarray::{Array1, Array2};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::Path;
use vpr_core::{BackboneKind, ExtractConfig};

/// Version 2: the header records the pipeline once, as its canonical string.
pub const FORMAT_VERSION: u32 = 2;
const MAGIC: &[u8; 8] = b"VPRMODEL";

/// What the model was trained on and how long it took.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    pub images_listed: usize,
    pub images_used: usize,
    pub images_skipped: usize,
    /// At most this many training images were used (a seeded sample of the listed ones).
    #[serde(default)]
    pub max_images: usize,
    pub local_features: usize,
    pub local_pca_samples: usize,
    pub codebook_samples: usize,
    pub kmeans_inertia: Vec<f64>,
    pub reduction_samples: usize,
    pub reduction_dim_requested: usize,
    pub reduction_dim_used: usize,
    /// Share of the training vectors' variance the descriptor PCA keeps.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reduction_explained_variance: Option<f64>,
    pub seconds: f64,
}

impl TrainingSummary {
    /// What a user should know about the descriptor reduction this training produced: fewer
    /// components than asked, and full whitening of nearly as many components as training
    /// vectors. The second is a trap, not a detail: whitened onto all n - 1 directions that n
    /// centred vectors span, those vectors become equidistant (their Gram matrix is a multiple of
    /// the centring matrix), so a database the model was trained on can no longer be searched
    /// (measured: Street View leave-one-out R@1 4.6 % for SPVP pca-w(2047) on 2,048 images,
    /// against 82.9 % with square-root whitening).
    pub fn reduction_notes(&self, whiten_power: f32) -> Vec<String> {
        let mut notes = Vec::new();
        if self.reduction_dim_used < self.reduction_dim_requested {
            notes.push(format!(
                "PCA to {} requested, {} training vectors allow {}",
                self.reduction_dim_requested, self.reduction_samples, self.reduction_dim_used
            ));
        }
        if whiten_power > 0.75 && self.reduction_dim_used > 0 && 2 * self.reduction_dim_used > self.reduction_samples {
            notes.push(format!(
                "full whitening of {} components from only {} training vectors makes those vectors nearly equidistant, \
                 so searching the images the model was trained on degrades: train on at least {} images or use a \
                 whitening power of 0.5 (pca-w({};p=0.5))",
                self.reduction_dim_used,
                self.reduction_samples,
                2 * self.reduction_dim_used,
                self.reduction_dim_requested
            ));
        }
        notes
    }
}

/// The JSON part of the artefact.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelHeader {
    pub format_version: u32,
    pub vpr_version: String,
    /// The pipeline (stored as its canonical string, parsed on load).
    pub pipeline: PipelineSpec,
    pub backbone_weights_sha256: String,
    pub max_side: u32,
    pub seed: u64,
    /// Length of the descriptors this model produces.
    pub output_dim: usize,
    pub training: TrainingSummary,
    /// (whiten, absolute eps) of every stored PCA, by array prefix.
    pub pcas: BTreeMap<String, (bool, f32)>,
}

/// The pooled-vector reduction.
#[derive(Debug, Clone)]
pub enum ReductionModel {
    Pca(Pca),
    Patch(SpvpPca),
}

/// A trained pipeline.
#[derive(Debug, Clone)]
pub struct Model {
    pub header: ModelHeader,
    pub local_pca: Option<Pca>,
    pub codebook: Option<Codebook>,
    pub idf: Option<Idf>,
    pub reduction: Option<ReductionModel>,
}

pub(crate) fn apply_local(local_pca: Option<&Pca>, f: &LocalFeatures) -> Result<LocalFeatures> {
    let Some(pca) = local_pca else { return Ok(f.clone()) };
    let mut g = f.clone();
    l2_normalize_rows(&mut g.desc);
    g.desc = pca.transform(g.desc.view())?;
    l2_normalize_rows(&mut g.desc);
    Ok(g)
}

pub(crate) fn pool_one(spec: &PipelineSpec, cb: Option<&Codebook>, idf: Option<&Idf>, f: &LocalFeatures) -> Result<Vec<f32>> {
    if let PoolingMethod::Rmac { levels } = spec.pooling {
        // R-MAC's regions are laid on the feature grid; the cell size is the features' scale.
        let stride = f.scale.first().copied().unwrap_or(16.0);
        return Ok(rmac_features(f, stride, levels)?);
    }
    let mut input = PoolInput::new(f);
    if let Some(cb) = cb {
        input = input.with_codebook(cb);
    }
    if let Some(idf) = idf {
        input = input.with_idf(idf);
    }
    Ok(spec.pooling.pool(&input)?)
}

impl Model {
    /// The descriptor of one image's local features (L2-normalised).
    pub fn describe(&self, f: &LocalFeatures) -> Result<Vec<f32>> {
        let g = apply_local(self.local_pca.as_ref(), f)?;
        let pooled = pool_one(&self.header.pipeline, self.codebook.as_ref(), self.idf.as_ref(), &g)?;
        let mut out = match &self.reduction {
            None => pooled,
            Some(ReductionModel::Pca(p)) => p.transform_vec(&pooled)?,
            Some(ReductionModel::Patch(p)) => p.apply(&pooled)?,
        };
        l2_normalize(&mut out);
        Ok(out)
    }

    /// The descriptors of a batch of images, one row each: pooling in parallel, then the
    /// reduction as one matrix product (for SPVP's 215,040-D PCA far faster than a product per
    /// image).
    pub fn describe_batch(&self, feats: &[LocalFeatures]) -> Result<Array2<f32>> {
        use rayon::prelude::*;
        let pooled: Vec<Vec<f32>> = feats
            .par_iter()
            .map(|f| {
                let g = apply_local(self.local_pca.as_ref(), f)?;
                pool_one(&self.header.pipeline, self.codebook.as_ref(), self.idf.as_ref(), &g)
            })
            .collect::<Result<_>>()?;
        let mut out = match &self.reduction {
            Some(ReductionModel::Pca(p)) => {
                let d = p.dim_in();
                let mut m = Array2::<f32>::zeros((pooled.len(), d));
                for (mut r, v) in m.rows_mut().into_iter().zip(&pooled) {
                    r.assign(&ndarray::ArrayView1::from(v.as_slice()));
                }
                drop(pooled);
                p.transform(m.view())?
            }
            Some(ReductionModel::Patch(p)) => {
                let rows: Vec<Vec<f32>> = pooled.par_iter().map(|v| p.apply(v)).collect::<std::result::Result<_, _>>()?;
                stack_rows(&rows, self.header.output_dim)?
            }
            None => stack_rows(&pooled, self.header.output_dim)?,
        };
        crate::local::l2_normalize_rows(&mut out);
        Ok(out)
    }

    pub fn extract_config(&self) -> ExtractConfig {
        self.header.pipeline.extract_config(self.header.max_side)
    }

    /// The pipeline this model computes.
    pub fn spec(&self) -> &PipelineSpec {
        &self.header.pipeline
    }

    /// Check that descriptors of this model can be computed with the backbone `name` whose weight
    /// file has sha256 `weights_sha256`.
    pub fn check_backbone(&self, backbone: BackboneKind, weights_sha256: &str) -> Result<()> {
        let want = self.header.pipeline.backbone;
        let name = backbone.name();
        if backbone != want {
            bail!("the model was trained on {want} features, not {name}: describe with --backbone {want} (or train a model for {name})");
        }
        if weights_sha256 != self.header.backbone_weights_sha256 {
            bail!(
                "the {name} weights installed (sha256 {weights_sha256}) differ from those the model was trained with ({})",
                self.header.backbone_weights_sha256
            );
        }
        Ok(())
    }

    // ---- serialisation ----

    /// Every PCA of the model with its array-name prefix.
    pub(crate) fn pcas(&self) -> Vec<(String, &Pca)> {
        let mut out = Vec::new();
        if let Some(p) = &self.local_pca {
            out.push(("local_pca".to_string(), p));
        }
        match &self.reduction {
            Some(ReductionModel::Pca(p)) => out.push(("reduction".to_string(), p)),
            Some(ReductionModel::Patch(sp)) => {
                out.extend((0..sp.layout.n_patches()).filter_map(|i| sp.pca_for(i).map(|p| (format!("reduction.patch{i}"), p))))
            }
            None => {}
        }
        out
    }

    /// Serialise to the artefact bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let mut arrays: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
        for (name, p) in self.pcas() {
            arrays.push((format!("{name}.mean"), vec![p.mean.len()], p.mean.to_vec()));
            arrays.push((format!("{name}.components"), p.components.shape().to_vec(), p.components.iter().copied().collect()));
            arrays.push((format!("{name}.eigenvalues"), vec![p.eigenvalues.len()], p.eigenvalues.to_vec()));
        }
        if let Some(cb) = &self.codebook {
            arrays.push(("codebook".into(), cb.centroids.shape().to_vec(), cb.centroids.iter().copied().collect()));
        }
        if let Some(idf) = &self.idf {
            arrays.push(("idf".into(), vec![idf.weights.len()], idf.weights.clone()));
        }
        let header = &self.header;
        let raw: Vec<(String, Vec<usize>, Vec<u8>)> =
            arrays.into_iter().map(|(n, s, d)| (n, s, d.iter().flat_map(|v| v.to_le_bytes()).collect())).collect();
        let views = raw
            .iter()
            .map(|(n, s, b)| Ok((n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)?)))
            .collect::<Result<Vec<_>>>()?;
        let meta = [("vpr".to_string(), serde_json::to_string(&header)?)].into_iter().collect();
        let st = safetensors::serialize(views, Some(meta))?;
        let mut out = Vec::with_capacity(st.len() + 44);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&st);
        let sum = Sha256::digest(&out);
        out.extend_from_slice(&sum);
        Ok(out)
    }

    /// Parse artefact bytes; every failure says what is wrong with the file.
    pub fn from_bytes(bytes: &[u8]) -> Result<Model> {
        if bytes.len() < 8 + 4 + 32 || &bytes[..8] != MAGIC {
            if bytes.len() >= 8 && &bytes[..8] == MAGIC {
                bail!("truncated model file ({} bytes)", bytes.len());
            }
            bail!("not a vpr model file (no VPRMODEL signature)");
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into()?);
        if version != FORMAT_VERSION {
            bail!("model file format version {version}; this vpr reads version {FORMAT_VERSION} (retrain the model with this vpr)");
        }
        let (body, sum) = bytes.split_at(bytes.len() - 32);
        if Sha256::digest(body).as_slice() != sum {
            bail!("model file is corrupt or truncated (checksum mismatch)");
        }
        let st = safetensors::SafeTensors::deserialize(&body[12..]).context("model arrays")?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&body[12..]).context("model header")?;
        let json = meta.metadata().as_ref().and_then(|m| m.get("vpr")).ok_or_else(|| anyhow!("model header missing"))?;
        let header: ModelHeader = serde_json::from_str(json).context("model header")?;
        let get = |name: &str| -> Result<(Vec<usize>, Vec<f32>)> {
            let t = st.tensor(name).with_context(|| format!("model lacks array {name}"))?;
            Ok((t.shape().to_vec(), t.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()))
        };
        let spec_whitening = header.pipeline.reduction.whitening();
        let pca = |name: &str| -> Result<Pca> {
            let (whiten, whiten_eps) = *header.pcas.get(name).ok_or_else(|| anyhow!("model lacks PCA {name}"))?;
            let (_, mean) = get(&format!("{name}.mean"))?;
            let (cs, comp) = get(&format!("{name}.components"))?;
            let (_, eig) = get(&format!("{name}.eigenvalues"))?;
            Ok(Pca {
                mean: Array1::from(mean),
                components: Array2::from_shape_vec((cs[0], cs[1]), comp)?,
                eigenvalues: Array1::from(eig),
                whiten,
                whiten_eps,
                // The power is part of the pipeline (pca-w(D;p=P)); only the reduction whitens.
                whiten_power: if name.starts_with("reduction") && spec_whitening > 0.0 { spec_whitening } else { 1.0 },
                explained_variance_ratio: 0.0,
            })
        };
        let spec = &header.pipeline;
        let local_pca = match spec.local {
            LocalTransform::Pca(_) => Some(pca("local_pca")?),
            _ => None,
        };
        let codebook = if spec.needs_codebook() {
            let (s, c) = get("codebook")?;
            Some(Codebook::new(Array2::from_shape_vec((s[0], s[1]), c)?)?)
        } else {
            None
        };
        let idf = if spec.pooling == PoolingMethod::Bow {
            Some(Idf { weights: get("idf")?.1, n_docs: header.training.reduction_samples })
        } else {
            None
        };
        let reduction = match spec.reduction {
            Reduction::None => None,
            Reduction::Pca { .. } => Some(ReductionModel::Pca(pca("reduction")?)),
            Reduction::PatchPca { .. } => {
                let PoolingMethod::Spvp { levels, .. } = &spec.pooling else { bail!("patch PCA without SPVP") };
                let cb = codebook.as_ref().ok_or_else(|| anyhow!("SPVP without codebook"))?;
                let layout = PyramidLayout::new(levels, cb.k(), cb.dim())?;
                let pcas = (0..layout.n_patches()).map(|i| pca(&format!("reduction.patch{i}"))).collect::<Result<Vec<_>>>()?;
                Some(ReductionModel::Patch(SpvpPca::new(layout, SpvpProjection::PerPatch(pcas))?))
            }
        };
        Ok(Model { header, local_pca, codebook, idf, reduction })
    }

    /// Write atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        vpr_data::write_atomic(path, &self.to_bytes()?).with_context(|| format!("{}: cannot write model", path.display()))
    }

    /// Read a model file; errors name the file.
    pub fn load(path: &Path) -> Result<Model> {
        let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read model", path.display()))?;
        Model::from_bytes(&bytes).with_context(|| format!("{}", path.display()))
    }
}

fn stack_rows(rows: &[Vec<f32>], d: usize) -> Result<Array2<f32>> {
    let mut m = Array2::<f32>::zeros((rows.len(), d));
    for (mut r, v) in m.rows_mut().into_iter().zip(rows) {
        if v.len() != d {
            bail!("a descriptor of length {}, expected {d}", v.len());
        }
        r.assign(&ndarray::ArrayView1::from(v.as_slice()));
    }
    Ok(m)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The trap `reduction_notes` warns about, shown on real numbers: fully whitened onto all
    /// n - 1 directions, n training vectors are equidistant; square-root whitening keeps them
    /// apart. And the note appears exactly for the first.
    #[test]
    fn full_whitening_onto_every_direction_makes_training_vectors_equidistant() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let (n, d) = (40, 200);
        // Four places, ten views each: views of one place are close, places far apart.
        let x = ndarray::Array2::from_shape_fn((n, d), |(i, j)| rng.random::<f32>() + if i % 4 == j % 4 { 3.0 } else { 0.0 });
        let dists = |p: f32| -> (f32, f32) {
            let mut cfg = vpr_linalg::pca::PcaConfig::new(n - 1, true, 0);
            cfg.whiten_power = p;
            let pca = vpr_linalg::pca::Pca::fit_with(x.view(), &cfg).unwrap();
            let y = pca.transform(x.view()).unwrap();
            let mut all = Vec::new();
            for a in 0..n {
                for b in a + 1..n {
                    all.push((&y.row(a) - &y.row(b)).mapv(|v| v * v).sum().sqrt());
                }
            }
            let (lo, hi) = all.iter().fold((f32::MAX, 0f32), |(lo, hi), &v| (lo.min(v), hi.max(v)));
            (lo, hi)
        };
        let (lo, hi) = dists(1.0);
        assert!(hi / lo < 1.01, "fully whitened: all pairwise distances alike ({lo}..{hi})");
        let (lo, hi) = dists(0.5);
        assert!(hi / lo > 1.5, "square-root whitened: places stay apart ({lo}..{hi})");
        let t = TrainingSummary { reduction_samples: n, reduction_dim_requested: 64, reduction_dim_used: n - 1, ..Default::default() };
        assert!(t.reduction_notes(1.0).iter().any(|s| s.contains("equidistant")));
        assert!(!t.reduction_notes(0.5).iter().any(|s| s.contains("equidistant")));
        assert!(t.reduction_notes(0.5).iter().any(|s| s.contains("allow 39")));
    }

    /// Synthetic local features: 12 images of 60 features in 16-D, clustered, spread over the image.
    pub(crate) fn features() -> Vec<LocalFeatures> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        (0..12)
            .map(|img| {
                let n = 60;
                // Each image shows 3 of 5 clusters, so words are not in every image (IDF > 0).
                let desc = Array2::from_shape_fn((n, 16), |(i, j)| (((i % 3) + img) % 5 == j % 5) as u8 as f32 + rng.random::<f32>() * 0.3);
                let xy = Array2::from_shape_fn((n, 2), |(i, c)| if c == 0 { (i * 37 % 320) as f32 } else { (i * 53 % 240) as f32 });
                let mut f = LocalFeatures::new(desc, xy, vec![1.0; n], (320, 240)).unwrap();
                f.scale = vec![16.0; n];
                f
            })
            .collect()
    }

    fn trained(spec: &str) -> Model {
        let spec: PipelineSpec = spec.parse().unwrap();
        let cfg = crate::train::TrainConfig { kmeans_iters: 10, ..Default::default() };
        crate::train::train(&spec, &features()[..], "abc", &cfg, TrainingSummary::default(), &|_| {}).unwrap()
    }

    #[test]
    fn round_trip_keeps_descriptors() {
        for spec in [
            "effnet-lite0/s16/top1000/pca8 | spvp(1,2;k=8) | patch-pca-w(6)",
            "effnet-lite0/s16/top1000/pca8 | vlad(k=8) | pca-w(10)",
            "effnet-lite0/s16/all/raw | gem(p=3) | none",
            "effnet-lite0/s16/all/raw | rmac(l=2) | none",
            "effnet-lite0/s16/top1000/l2 | bow(k=8) | none",
        ] {
            let m = trained(spec);
            let back = Model::from_bytes(&m.to_bytes().unwrap()).unwrap();
            assert!(back.header == m.header, "{spec}: header changed in the round trip");
            let f = &features()[3];
            let (a, b) = (m.describe(f).unwrap(), back.describe(f).unwrap());
            assert!(a == b, "{spec}: descriptors changed in the round trip");
            assert_eq!(a.len(), m.header.output_dim, "{spec}");
            let n2: f32 = a.iter().map(|v| v * v).sum();
            assert!((n2 - 1.0).abs() < 1e-4, "{spec}: squared norm {n2}");
        }
        // With 12 training images a PCA to 10 keeps 10; patch PCA to 6 gives 5 patches x 6.
        assert_eq!(trained("effnet-lite0/s16/top1000/pca8 | spvp(1,2;k=8) | patch-pca-w(6)").header.output_dim, 30);
    }

    #[test]
    fn training_is_deterministic_for_a_seed() {
        let a = trained("effnet-lite0/s16/top1000/pca8 | spvp(1,2;k=8) | pca(8)");
        let b = trained("effnet-lite0/s16/top1000/pca8 | spvp(1,2;k=8) | pca(8)");
        assert!(a.codebook.as_ref().unwrap().centroids == b.codebook.as_ref().unwrap().centroids, "codebooks differ");
        assert!(a.header.training.kmeans_inertia == b.header.training.kmeans_inertia);
        let f = &features()[0];
        assert!(a.describe(f).unwrap() == b.describe(f).unwrap(), "descriptors differ");
    }

    #[test]
    fn bad_model_files_are_clear_errors() {
        let bytes = trained("effnet-lite0/s16/top1000/pca8 | vlad(k=8) | none").to_bytes().unwrap();
        let err = |b: &[u8]| Model::from_bytes(b).unwrap_err().to_string();
        let mut other = bytes.clone();
        other[8..12].copy_from_slice(&7u32.to_le_bytes());
        assert!(err(&other).contains("format version 7"), "{}", err(&other));
        assert!(err(&bytes[..bytes.len() / 2]).contains("checksum"));
        assert!(err(&bytes[..20]).contains("truncated"));
        let mut flipped = bytes.clone();
        flipped[100] ^= 1;
        assert!(err(&flipped).contains("checksum"));
        assert!(err(b"hello, this is not a model at all, really").contains("not a vpr model"));
        let m = Model::from_bytes(&bytes).unwrap();
        assert!(m.check_backbone(BackboneKind::Xfeat, "abc").unwrap_err().to_string().contains("trained on effnet-lite0"));
        assert!(m.check_backbone(BackboneKind::EffnetLite0, "xyz").unwrap_err().to_string().contains("differ"));
        m.check_backbone(BackboneKind::EffnetLite0, "abc").unwrap();
    }
}
