//! Emitting ONNX graphs from Rust.
//!
//! The networks are described in code (see `effnet` and `xfeat`) and serialised as ONNX `ModelProto`s,
//! so ONNX Runtime can run them without any exporter (and without PyTorch). Only the subset of the
//! ONNX schema the backbones need is declared; field numbers follow `onnx.proto` (IR version 8).

use prost::Message;

#[derive(Clone, PartialEq, Message)]
pub struct ModelProto {
    #[prost(int64, tag = "1")]
    pub ir_version: i64,
    #[prost(string, tag = "2")]
    pub producer_name: String,
    #[prost(string, tag = "3")]
    pub producer_version: String,
    #[prost(string, tag = "6")]
    pub doc_string: String,
    #[prost(message, optional, tag = "7")]
    pub graph: Option<GraphProto>,
    #[prost(message, repeated, tag = "8")]
    pub opset_import: Vec<OperatorSetIdProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct OperatorSetIdProto {
    #[prost(string, tag = "1")]
    pub domain: String,
    #[prost(int64, tag = "2")]
    pub version: i64,
}

#[derive(Clone, PartialEq, Message)]
pub struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    pub node: Vec<NodeProto>,
    #[prost(string, tag = "2")]
    pub name: String,
    #[prost(message, repeated, tag = "5")]
    pub initializer: Vec<TensorProto>,
    #[prost(message, repeated, tag = "11")]
    pub input: Vec<ValueInfoProto>,
    #[prost(message, repeated, tag = "12")]
    pub output: Vec<ValueInfoProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct NodeProto {
    #[prost(string, repeated, tag = "1")]
    pub input: Vec<String>,
    #[prost(string, repeated, tag = "2")]
    pub output: Vec<String>,
    #[prost(string, tag = "3")]
    pub name: String,
    #[prost(string, tag = "4")]
    pub op_type: String,
    #[prost(message, repeated, tag = "5")]
    pub attribute: Vec<AttributeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct AttributeProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(float, tag = "2")]
    pub f: f32,
    #[prost(int64, tag = "3")]
    pub i: i64,
    #[prost(bytes = "vec", tag = "4")]
    pub s: Vec<u8>,
    #[prost(float, repeated, tag = "7")]
    pub floats: Vec<f32>,
    #[prost(int64, repeated, tag = "8")]
    pub ints: Vec<i64>,
    #[prost(int32, tag = "20")]
    pub r#type: i32,
}

#[derive(Clone, PartialEq, Message)]
pub struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    pub dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    pub data_type: i32,
    #[prost(string, tag = "8")]
    pub name: String,
    #[prost(bytes = "vec", tag = "9")]
    pub raw_data: Vec<u8>,
}

#[derive(Clone, PartialEq, Message)]
pub struct ValueInfoProto {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(message, optional, tag = "2")]
    pub r#type: Option<TypeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct TypeProto {
    #[prost(message, optional, tag = "1")]
    pub tensor_type: Option<TensorTypeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct TensorTypeProto {
    #[prost(int32, tag = "1")]
    pub elem_type: i32,
    #[prost(message, optional, tag = "2")]
    pub shape: Option<TensorShapeProto>,
}

#[derive(Clone, PartialEq, Message)]
pub struct TensorShapeProto {
    #[prost(message, repeated, tag = "1")]
    pub dim: Vec<Dimension>,
}

#[derive(Clone, PartialEq, Message)]
pub struct Dimension {
    #[prost(int64, tag = "1")]
    pub dim_value: i64,
    #[prost(string, tag = "2")]
    pub dim_param: String,
}

const FLOAT: i32 = 1;
const INT64: i32 = 7;
const ATTR_FLOAT: i32 = 1;
const ATTR_INT: i32 = 2;
const ATTR_STRING: i32 = 3;
const ATTR_INTS: i32 = 7;

/// An attribute value for [`GraphBuilder::op`].
pub enum Attr {
    Int(i64),
    Float(f32),
    Ints(Vec<i64>),
    Str(&'static str),
}

/// A dimension of a graph input/output: fixed or symbolic (batch, height, width).
#[derive(Clone)]
pub enum Dim {
    Fixed(i64),
    Named(&'static str),
}

/// Builds one ONNX graph node by node; every node has one output, named automatically.
pub struct GraphBuilder {
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    counter: usize,
}

fn value_info(name: &str, dims: &[Dim]) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| match d {
            Dim::Fixed(v) => Dimension { dim_value: *v, dim_param: String::new() },
            Dim::Named(n) => Dimension { dim_value: 0, dim_param: n.to_string() },
        })
        .collect();
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            tensor_type: Some(TensorTypeProto { elem_type: FLOAT, shape: Some(TensorShapeProto { dim }) }),
        }),
    }
}

impl Default for GraphBuilder {
    fn default() -> Self {
        Self::new()
    }
}

impl GraphBuilder {
    pub fn new() -> Self {
        GraphBuilder { nodes: vec![], initializers: vec![], inputs: vec![], outputs: vec![], counter: 0 }
    }

    /// Declare a float32 graph input.
    pub fn input(&mut self, name: &str, dims: &[Dim]) -> String {
        self.inputs.push(value_info(name, dims));
        name.to_string()
    }

    /// Expose `value` as graph output `name` (through an Identity so names are the caller's).
    pub fn output(&mut self, value: &str, name: &str, dims: &[Dim]) {
        self.nodes.push(NodeProto {
            input: vec![value.to_string()],
            output: vec![name.to_string()],
            name: format!("out_{name}"),
            op_type: "Identity".into(),
            attribute: vec![],
        });
        self.outputs.push(value_info(name, dims));
    }

    fn fresh(&mut self, stem: &str) -> String {
        self.counter += 1;
        format!("{stem}_{}", self.counter)
    }

    /// A float32 constant.
    pub fn constant(&mut self, stem: &str, dims: &[usize], data: &[f32]) -> String {
        assert_eq!(dims.iter().product::<usize>(), data.len(), "constant {stem}: dims do not match data");
        let name = self.fresh(stem);
        let raw = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.initializers.push(TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: FLOAT,
            name: name.clone(),
            raw_data: raw,
        });
        name
    }

    /// An int64 constant (shapes, axes).
    pub fn constant_i64(&mut self, stem: &str, data: &[i64]) -> String {
        let name = self.fresh(stem);
        self.initializers.push(TensorProto {
            dims: vec![data.len() as i64],
            data_type: INT64,
            name: name.clone(),
            raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        });
        name
    }

    /// Add a node of type `op`; returns its (single) output name.
    pub fn op(&mut self, op: &str, inputs: &[&str], attrs: Vec<(&str, Attr)>) -> String {
        let out = self.fresh(&op.to_lowercase());
        let attribute = attrs
            .into_iter()
            .map(|(name, a)| {
                let mut p = AttributeProto { name: name.to_string(), ..Default::default() };
                match a {
                    Attr::Int(i) => {
                        p.i = i;
                        p.r#type = ATTR_INT
                    }
                    Attr::Float(f) => {
                        p.f = f;
                        p.r#type = ATTR_FLOAT
                    }
                    Attr::Ints(v) => {
                        p.ints = v;
                        p.r#type = ATTR_INTS
                    }
                    Attr::Str(s) => {
                        p.s = s.as_bytes().to_vec();
                        p.r#type = ATTR_STRING
                    }
                }
                p
            })
            .collect();
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![out.clone()],
            name: out.clone(),
            op_type: op.to_string(),
            attribute,
        });
        out
    }

    /// 2-D convolution. `weight` is (O, I/groups, kh, kw); `pads` are [top, left, bottom, right].
    pub fn conv(
        &mut self,
        x: &str,
        weight: &crate::torch::Tensor,
        bias: Option<&[f32]>,
        stride: usize,
        pads: [usize; 4],
        groups: usize,
    ) -> String {
        let w = self.constant("w", &weight.shape, &weight.data);
        let b = bias.map(|b| self.constant("b", &[b.len()], b));
        let (kh, kw) = (weight.shape[2] as i64, weight.shape[3] as i64);
        let mut ins = vec![x, w.as_str()];
        if let Some(b) = &b {
            ins.push(b.as_str());
        }
        self.op(
            "Conv",
            &ins,
            vec![
                ("kernel_shape", Attr::Ints(vec![kh, kw])),
                ("strides", Attr::Ints(vec![stride as i64, stride as i64])),
                ("pads", Attr::Ints(pads.iter().map(|&p| p as i64).collect())),
                ("group", Attr::Int(groups as i64)),
                ("dilations", Attr::Ints(vec![1, 1])),
            ],
        )
    }

    /// Serialise the finished graph as an ONNX model (opset 17).
    pub fn finish(self, name: &str, doc: &str) -> Vec<u8> {
        ModelProto {
            ir_version: 8,
            producer_name: "vpr".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            doc_string: doc.into(),
            graph: Some(GraphProto {
                node: self.nodes,
                name: name.into(),
                initializer: self.initializers,
                input: self.inputs,
                output: self.outputs,
            }),
            opset_import: vec![OperatorSetIdProto { domain: String::new(), version: 17 }],
        }
        .encode_to_vec()
    }
}

/// Fold an inference-mode batch norm into the preceding convolution's weight and bias:
/// w' = w * g / sqrt(var + eps), b' = beta + (b - mean) * g / sqrt(var + eps).
/// `gamma`/`beta` are None for `affine=False` batch norms (XFeat).
pub fn fold_batch_norm(
    weight: &crate::torch::Tensor,
    bias: Option<&[f32]>,
    gamma: Option<&[f32]>,
    beta: Option<&[f32]>,
    mean: &[f32],
    var: &[f32],
    eps: f32,
) -> (crate::torch::Tensor, Vec<f32>) {
    let out_ch = weight.shape[0];
    let per = weight.numel() / out_ch;
    let mut w = weight.clone();
    let mut b = vec![0f32; out_ch];
    for o in 0..out_ch {
        let g = gamma.map_or(1.0, |g| g[o]);
        let scale = g / (var[o] + eps).sqrt();
        for v in &mut w.data[o * per..(o + 1) * per] {
            *v *= scale;
        }
        let b0 = bias.map_or(0.0, |b| b[o]);
        b[o] = beta.map_or(0.0, |be| be[o]) + (b0 - mean[o]) * scale;
    }
    (w, b)
}
