//! Images to local features, in batches, with decoding overlapped with inference: a producer thread
//! decodes and resizes the next chunk while ONNX Runtime runs the current one. A file that cannot be
//! read is reported to the sink as an error for that image and the rest goes on.

use crate::local::{extract_batch, prepare_for, ExtractConfig, LocalFeatures, Prepared};
use crate::Backbone;
use anyhow::Result;
use rayon::prelude::*;
use std::path::PathBuf;
use std::sync::mpsc::sync_channel;

/// Extract local features of `paths`; `sink(index, result)` is called once per image, in input order
/// within each chunk.
pub fn extract_images(
    net: &mut Backbone,
    paths: &[PathBuf],
    cfg: ExtractConfig,
    batch: usize,
    limits: vpr_data::ImageLimits,
    mut sink: impl FnMut(usize, std::result::Result<LocalFeatures, String>) -> Result<()>,
) -> Result<()> {
    let batch = batch.max(1);
    let (tx, rx) = sync_channel::<Vec<(usize, std::result::Result<Prepared, String>)>>(1);
    std::thread::scope(|scope| -> Result<()> {
        scope.spawn(move || {
            for (c, chunk) in paths.chunks(batch).enumerate() {
                let prepared: Vec<_> = chunk
                    .par_iter()
                    .enumerate()
                    .map(|(i, p)| {
                        let r = vpr_data::load_rgb(p, limits).map(|img| prepare_for(&img, &cfg)).map_err(|e| e.to_string());
                        (c * batch + i, r)
                    })
                    .collect();
                if tx.send(prepared).is_err() {
                    return; // the consumer stopped on an error
                }
            }
        });
        for chunk in rx {
            let mut results: Vec<(usize, std::result::Result<LocalFeatures, String>)> = Vec::with_capacity(chunk.len());
            let mut ok: Vec<(usize, Prepared)> = Vec::new();
            for (i, r) in chunk {
                match r {
                    Ok(p) => ok.push((i, p)),
                    Err(e) => results.push((i, Err(e))),
                }
            }
            // Images of one network size go through the network together.
            let mut sizes: Vec<_> = ok.iter().map(|(_, p)| p.tensor.dim()).collect();
            sizes.sort();
            sizes.dedup();
            for dim in sizes {
                let group: Vec<&(usize, Prepared)> = ok.iter().filter(|(_, p)| p.tensor.dim() == dim).collect();
                let refs: Vec<&Prepared> = group.iter().map(|(_, p)| p).collect();
                let feats = extract_batch(net, &refs, cfg)?;
                results.extend(group.iter().map(|(i, _)| *i).zip(feats.into_iter().map(Ok)));
            }
            results.sort_by_key(|(i, _)| *i);
            for (i, r) in results {
                sink(i, r)?;
            }
        }
        Ok(())
    })
}
