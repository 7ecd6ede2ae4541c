//! The backbones vpr offers, by name, behind one interface: load weights from the vpr home, emit the
//! graph, run batches, and return named dense maps.

use crate::runtime::{Net, SessionOptions};
use crate::{effnet, store, xfeat};
use anyhow::{bail, Result};
use ndarray::{Array4, ArrayD, ArrayView4};
use std::path::Path;

pub use vpr_core::BackboneKind;

/// The EfficientNet variant behind a backbone name (None: XFeat).
fn variant(kind: BackboneKind) -> Option<effnet::Variant> {
    match kind {
        BackboneKind::EffnetLite0 => Some(effnet::LITE0),
        BackboneKind::EffnetLite2 => Some(effnet::LITE2),
        BackboneKind::Xfeat => None,
    }
}

/// Which outputs a session computes. EfficientNets can stop early (a stride-16 cut runs in about
/// 60% of the full network's time); XFeat always computes its three maps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Head {
    /// Everything: s8, s16, s32 and logits (EfficientNet); feats, keypoint_logits, reliability (XFeat).
    All,
    /// ImageNet logits only.
    Logits,
    /// What local features need: s16 for EfficientNet, all maps for XFeat.
    LocalFeatures,
}

/// A loaded backbone.
pub struct Backbone {
    pub kind: BackboneKind,
    net: Net,
    /// sha256 of the converted weight file, so artefacts can record exactly what made them.
    pub weights_sha256: String,
}

impl Backbone {
    /// Load `kind` from the vpr home and build a session for `head`.
    pub fn load(home: &Path, kind: BackboneKind, head: Head, opts: SessionOptions) -> Result<Backbone> {
        // The weight file is read once: parsed for the graph and hashed for the record.
        let weights = store::read_weights(home, kind.name())?;
        let onnx = Self::graph_from(kind, head, &weights.state)?;
        let net = Net::from_onnx(home, &onnx, opts)?;
        Ok(Backbone { kind, net, weights_sha256: weights.sha256 })
    }

    /// The ONNX graph vpr emits for `kind` and `head` (also used by benchmarks and exports).
    pub fn graph(home: &Path, kind: BackboneKind, head: Head) -> Result<Vec<u8>> {
        Self::graph_from(kind, head, &store::read_weights(home, kind.name())?.state)
    }

    fn graph_from(kind: BackboneKind, head: Head, w: &crate::torch::StateDict) -> Result<Vec<u8>> {
        match variant(kind) {
            Some(v) => {
                let outs = match head {
                    Head::All => effnet::Outputs::ALL,
                    Head::Logits => effnet::Outputs::LOGITS,
                    Head::LocalFeatures => effnet::Outputs::S16,
                };
                effnet::build_graph(v, w, outs)
            }
            None => xfeat::build_graph(w),
        }
    }

    /// Output names, in the order [`Backbone::run`] returns them.
    pub fn output_names(&self) -> &[String] {
        self.net.output_names()
    }

    /// Run a batch of RGB 0..255 images (N, 3, H, W), H and W multiples of 32.
    pub fn run(&mut self, batch: ArrayView4<f32>) -> Result<Vec<ArrayD<f32>>> {
        let (_, c, h, w) = batch.dim();
        if c != 3 || h % 32 != 0 || w % 32 != 0 || h == 0 || w == 0 {
            bail!("backbone input must be (N, 3, H, W) with H, W multiples of 32; got {:?}", batch.dim());
        }
        self.net.run(batch)
    }

    /// Run and return one named output.
    pub fn run_output(&mut self, batch: ArrayView4<f32>, name: &str) -> Result<ArrayD<f32>> {
        let i = self.output_names().iter().position(|n| n == name);
        let Some(i) = i else { bail!("{} has no output {name}", self.kind.name()) };
        Ok(self.run(batch)?.swap_remove(i))
    }
}

/// RGB image to a (1, 3, H, W) float tensor of 0..255 values.
pub fn image_tensor(img: &image::RgbImage) -> Array4<f32> {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let mut t = Array4::<f32>::zeros((1, 3, h, w));
    {
        let s = t.as_slice_mut().expect("fresh array is contiguous");
        let plane = h * w;
        for (i, p) in img.pixels().enumerate() {
            s[i] = p[0] as f32;
            s[plane + i] = p[1] as f32;
            s[2 * plane + i] = p[2] as f32;
        }
    }
    t
}
