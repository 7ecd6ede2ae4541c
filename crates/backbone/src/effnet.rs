//! EfficientNet-Lite (Tan & Le 2019, "Lite" variant: no squeeze-excitation, ReLU6, fixed stem/head),
//! as an ONNX graph built from the PyTorch port's weights (`efficientnet-lite-pytorch` 0.1.0).
//!
//! Input: RGB 0..255 float, NCHW, H and W multiples of 32; the graph normalises (x - 127) / 128 itself.
//! Outputs: the last MBConv block at stride 8, 16 and 32, and the ImageNet logits.
//!
//! Padding: the PyTorch port pads like TensorFlow's "SAME", with the amounts fixed when the model is
//! constructed for its design resolution (224 for lite0, 260 for lite2). We reproduce exactly that, so
//! outputs match PyTorch's; for lite0 (and for every stride-2 layer fed an even size) it equals
//! TensorFlow's dynamic SAME padding on any input whose sides are multiples of 32.

use crate::onnx::{fold_batch_norm, Attr, Dim, GraphBuilder};
use crate::torch::{tensor as get, StateDict};
use anyhow::Result;

/// One EfficientNet-Lite size.
#[derive(Clone, Copy, Debug)]
pub struct Variant {
    pub width: f64,
    pub depth: f64,
    /// Resolution the PyTorch port builds its static padding for.
    pub design_size: usize,
}

pub const LITE0: Variant = Variant { width: 1.0, depth: 1.0, design_size: 224 };
pub const LITE2: Variant = Variant { width: 1.1, depth: 1.2, design_size: 260 };

/// (repeats, kernel, stride, expand ratio, input filters, output filters) of the seven stages.
const STAGES: [(usize, usize, usize, usize, usize, usize); 7] = [
    (1, 3, 1, 1, 32, 16),
    (2, 3, 2, 6, 16, 24),
    (2, 5, 2, 6, 24, 40),
    (3, 3, 2, 6, 40, 80),
    (3, 5, 1, 6, 80, 112),
    (4, 5, 2, 6, 112, 192),
    (1, 3, 1, 6, 192, 320),
];

/// Which stage ends at which stride.
const S8_STAGE: usize = 2;
const S16_STAGE: usize = 4;
const S32_STAGE: usize = 6;
const BN_EPS: f32 = 1e-3;

fn round_filters(f: usize, width: f64) -> usize {
    let divisor = 8.0;
    let scaled = f as f64 * width;
    let mut new = ((scaled + divisor / 2.0) as usize / 8 * 8).max(8);
    if (new as f64) < 0.9 * scaled {
        new += 8;
    }
    new
}

fn round_repeats(r: usize, depth: f64) -> usize {
    (depth * r as f64).ceil() as usize
}

/// Channels of the stride-8, 16 and 32 outputs.
pub fn channels(v: Variant) -> [usize; 3] {
    [S8_STAGE, S16_STAGE, S32_STAGE].map(|s| round_filters(STAGES[s].5, v.width))
}

/// Padding [top, left, bottom, right] of TF "SAME" for `size` x `size` input, kernel k, stride s.
fn same_pads(size: usize, k: usize, s: usize) -> [usize; 4] {
    let out = size.div_ceil(s);
    let total = ((out - 1) * s + k).saturating_sub(size);
    let (a, b) = (total / 2, total - total / 2);
    [a, a, b, b]
}

/// What the graph should produce; the graph stops after the deepest requested output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outputs {
    pub s8: bool,
    pub s16: bool,
    pub s32: bool,
    pub logits: bool,
}

impl Outputs {
    pub const ALL: Outputs = Outputs { s8: true, s16: true, s32: true, logits: true };
    pub const LOGITS: Outputs = Outputs { s8: false, s16: false, s32: false, logits: true };
    pub const S16: Outputs = Outputs { s8: false, s16: true, s32: false, logits: false };
}

struct Builder<'a> {
    g: GraphBuilder,
    w: &'a StateDict,
}

impl Builder<'_> {
    /// Conv (no bias) + folded batch norm + optional ReLU6.
    fn conv_bn(&mut self, x: &str, conv: &str, bn: &str, stride: usize, pads: [usize; 4], groups: usize, relu6: bool) -> Result<String> {
        let wt = get(self.w, &format!("{conv}.weight"))?;
        let (wf, bf) = fold_batch_norm(
            wt,
            None,
            Some(&get(self.w, &format!("{bn}.weight"))?.data),
            Some(&get(self.w, &format!("{bn}.bias"))?.data),
            &get(self.w, &format!("{bn}.running_mean"))?.data,
            &get(self.w, &format!("{bn}.running_var"))?.data,
            BN_EPS,
        );
        let y = self.g.conv(x, &wf, Some(&bf), stride, pads, groups);
        Ok(if relu6 { self.relu6(&y) } else { y })
    }

    fn relu6(&mut self, x: &str) -> String {
        let lo = self.g.constant("zero", &[], &[0.0]);
        let hi = self.g.constant("six", &[], &[6.0]);
        self.g.op("Clip", &[x, &lo, &hi], vec![])
    }
}

/// Build the ONNX graph of an EfficientNet-Lite with the given weights.
pub fn build_graph(v: Variant, weights: &StateDict, outputs: Outputs) -> Result<Vec<u8>> {
    let mut b = Builder { g: GraphBuilder::new(), w: weights };
    let nchw = [Dim::Named("batch"), Dim::Fixed(3), Dim::Named("height"), Dim::Named("width")];
    let x = b.g.input("image", &nchw);
    // (x - 127) / 128
    let mean = b.g.constant("mean", &[], &[127.0]);
    let scale = b.g.constant("scale", &[], &[1.0 / 128.0]);
    let x = b.g.op("Sub", &[&x, &mean], vec![]);
    let x = b.g.op("Mul", &[&x, &scale], vec![]);

    let mut size = v.design_size;
    let mut x = b.conv_bn(&x, "_conv_stem", "_bn0", 2, same_pads(size, 3, 2), 1, true)?;
    size = size.div_ceil(2);

    let last_stage = if outputs.logits || outputs.s32 {
        S32_STAGE
    } else if outputs.s16 {
        S16_STAGE
    } else {
        S8_STAGE
    };
    let dyn_map = |c: usize| [Dim::Named("batch"), Dim::Fixed(c as i64), Dim::Named("h"), Dim::Named("w")];
    let mut block = 0usize;
    for (si, &(r, k, s, e, fin, fout)) in STAGES.iter().enumerate() {
        let fixed = si == 0 || si == STAGES.len() - 1;
        let repeats = if fixed { r } else { round_repeats(r, v.depth) };
        let mut cin = if si == 0 { 32 } else { round_filters(fin, v.width) };
        let cout = round_filters(fout, v.width);
        for rep in 0..repeats {
            let stride = if rep == 0 { s } else { 1 };
            let p = format!("_blocks.{block}");
            let input = x.clone();
            let mut h = x.clone();
            if e != 1 {
                h = b.conv_bn(&h, &format!("{p}._expand_conv"), &format!("{p}._bn0"), 1, [0; 4], 1, true)?;
            }
            let hidden = cin * e;
            h = b.conv_bn(&h, &format!("{p}._depthwise_conv"), &format!("{p}._bn1"), stride, same_pads(size, k, stride), hidden, true)?;
            size = size.div_ceil(stride);
            h = b.conv_bn(&h, &format!("{p}._project_conv"), &format!("{p}._bn2"), 1, [0; 4], 1, false)?;
            if stride == 1 && cin == cout {
                h = b.g.op("Add", &[&h, &input], vec![]);
            }
            x = h;
            cin = cout;
            block += 1;
        }
        match si {
            S8_STAGE if outputs.s8 => b.g.output(&x, "s8", &dyn_map(cout)),
            S16_STAGE if outputs.s16 => b.g.output(&x, "s16", &dyn_map(cout)),
            S32_STAGE if outputs.s32 => b.g.output(&x, "s32", &dyn_map(cout)),
            _ => {}
        }
        if si == last_stage {
            break;
        }
    }
    if outputs.logits {
        let h = b.conv_bn(&x, "_conv_head", "_bn1", 1, [0; 4], 1, true)?;
        let pooled = b.g.op("GlobalAveragePool", &[&h], vec![]);
        let flat = b.g.op("Flatten", &[&pooled], vec![("axis", Attr::Int(1))]);
        let fc_w = get(weights, "_fc.weight")?;
        let fc_b = get(weights, "_fc.bias")?;
        let wn = b.g.constant("fc_w", &fc_w.shape, &fc_w.data);
        let bn = b.g.constant("fc_b", &fc_b.shape, &fc_b.data);
        let logits = b.g.op("Gemm", &[&flat, &wn, &bn], vec![("transB", Attr::Int(1))]);
        b.g.output(&logits, "logits", &[Dim::Named("batch"), Dim::Fixed(fc_w.shape[0] as i64)]);
    }
    Ok(b.g.finish("efficientnet-lite", "EfficientNet-Lite emitted by vpr from PyTorch weights"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_rounding_matches_the_port() {
        assert_eq!(channels(LITE0), [40, 112, 320]);
        assert_eq!(channels(LITE2), [48, 120, 352]);
        assert_eq!(round_repeats(3, 1.2), 4);
    }

    #[test]
    fn same_padding() {
        assert_eq!(same_pads(224, 3, 2), [0, 0, 1, 1]);
        assert_eq!(same_pads(65, 5, 2), [2, 2, 2, 2]);
        assert_eq!(same_pads(56, 5, 1), [2, 2, 2, 2]);
    }
}
