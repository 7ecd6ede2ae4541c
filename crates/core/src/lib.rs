//! The plain types every stage of vpr shares, below all of them: what a backbone produces
//! ([`LocalFeatures`]), how it is asked to ([`ExtractConfig`], [`BackboneKind`], [`Layer`]), what
//! the index returns ([`Hit`], [`ItemId`]) and about what ([`Place`]), and what the online stage
//! answers ([`Estimate`]). No IO, no networks, no search: a stage that needs only these types
//! depends on this crate and not on the stage that makes them.

pub mod backbone;
pub mod estimate;
pub mod features;
pub mod hash;
pub mod hit;
pub mod memory;
pub mod place;
pub mod stats;

pub use backbone::{BackboneKind, Layer};
pub use estimate::Estimate;
pub use features::{l2_normalize, l2_normalize_rows, ExtractConfig, LocalFeatures, Mode, DEFAULT_TOP_K};
pub use hash::sha256_hex;
pub use hit::{Hit, ItemId};
pub use place::{Match, Place};
