//! Pretrained CNN backbones for vpr.
//!
//! PyTorch weight files are read without PyTorch (`torch`), the networks are written out as ONNX
//! graphs by this crate (`onnx`, `effnet`, `xfeat`), and run by ONNX Runtime (`runtime`). `store`
//! fetches and verifies everything through the package registries.

pub mod backbone;
pub mod effnet;
pub mod keypoints;
pub mod local;
pub mod onnx;
pub mod pipeline;
pub mod runtime;
pub mod store;
pub mod torch;
pub mod xfeat;

pub use backbone::{image_tensor, Backbone, BackboneKind, Head};
pub use runtime::{set_device, Device, SessionOptions};
