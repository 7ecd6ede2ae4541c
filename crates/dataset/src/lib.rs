//! Datasets of visual place recognition: which images form the database and the queries, where
//! each was taken, and which database images count as correct for each query.
//!
//! Both the offline stage (`vpr index build` reads positions from any of these layouts) and the
//! evaluation use this crate; it knows nothing of features or metrics.
//!
//! * [`dataset`]: the manifest ([`Dataset`], [`Item`]) and explicit positives.
//! * [`import`]: the on-disk layouts of VPR benchmarks (Daejeon520, VPR-Bench, Patch-NetVLAD,
//!   NetVLAD `.mat`, Mapillary SLS, position CSVs, `@UTM@` file names, sequences, JSON manifests).
//! * [`mat5`]: a MATLAB 5/7 MAT-file reader for the NetVLAD ground truth.
//! * [`truth`]: ground truth from coordinates or the authors' annotations.
//! * [`subset`]: excluding unusable images (missing, unreadable, without a position) while keeping
//!   the positives consistent.

pub mod dataset;
pub mod error;
pub mod import;
pub mod mat5;
pub mod npy_object;
pub mod protocol;
pub mod subset;
pub mod truth;

pub use dataset::{Dataset, Item, Positives, ThresholdPositives};
pub use error::{DatasetError, Result};
pub use import::{detect, import, Format, NetVladMatOptions, PatchNetVladOptions};
pub use truth::{
    agreement, from_positions, from_positions_multi, ground_truth, ground_truths, ground_truths_filtered, Agreement, TruthFilter,
    TruthSource, TruthUsed,
};
pub use vpr_geo::Position;
