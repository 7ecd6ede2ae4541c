//! The model inside an index directory.
//!
//! Descriptors of different pipelines (or of one pipeline trained twice) are not comparable. The
//! index therefore keeps its own copy of the model file, and the sha256 of that file is what the
//! index's `meta.json` records: opening an index verifies the copy against the record, and adding
//! images with a model file refuses one whose bytes differ.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use vpr_index::ModelRecord;
use vpr_pool::model::Model;

/// File name of the model copy inside an index directory.
pub const MODEL_FILE: &str = "model.vprmodel";

pub fn model_path(index_dir: &Path) -> PathBuf {
    index_dir.join(MODEL_FILE)
}

/// The record an index keeps of a model: a summary of its header (for `vpr index info`) and the
/// sha256 of the file's bytes.
pub fn record(model: &Model, bytes: &[u8]) -> ModelRecord {
    let h = &model.header;
    ModelRecord {
        record: serde_json::json!({
            "file": MODEL_FILE,
            "pipeline": h.pipeline.to_string(),
            "output_dim": h.output_dim,
            "backbone": h.pipeline.backbone.name(),
            "backbone_weights_sha256": h.backbone_weights_sha256,
            "seed": h.seed,
        }),
        sha256: vpr_core::sha256_hex(bytes),
    }
}

/// Reads and parses a model file, returning it with its bytes.
pub fn read_model(path: &Path) -> Result<(Model, Vec<u8>)> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read model", path.display()))?;
    let model = Model::from_bytes(&bytes).with_context(|| path.display().to_string())?;
    Ok((model, bytes))
}

/// Copies the model into the index directory (atomically) unless an identical copy is there.
pub fn install(index_dir: &Path, bytes: &[u8]) -> Result<()> {
    let dst = model_path(index_dir);
    if std::fs::read(&dst).is_ok_and(|have| have == bytes) {
        return Ok(());
    }
    std::fs::create_dir_all(index_dir).with_context(|| format!("creating {}", index_dir.display()))?;
    vpr_data::write_atomic(&dst, bytes).with_context(|| format!("writing {}", dst.display()))
}

/// Loads the index's model copy and checks it is the one `expected` (from meta.json) records.
pub fn load(index_dir: &Path, expected: &ModelRecord) -> Result<Model> {
    let path = model_path(index_dir);
    let (model, bytes) = read_model(&path)?;
    let got = vpr_core::sha256_hex(&bytes);
    if got != expected.sha256 {
        bail!("{}: sha256 {got} differs from the model this index was built with ({})", path.display(), expected.sha256);
    }
    Ok(model)
}
