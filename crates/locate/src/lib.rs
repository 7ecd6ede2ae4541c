//! The online stage of visual place recognition: "where was this photo taken?"
//!
//! An index directory ([`vpr_index::store`]) holds the database descriptors and the search
//! structure; this crate adds the trained pipeline to it ([`artefact`]: `model.vprmodel`, its
//! sha256 recorded in the index's meta), so a query is always described with exactly the settings
//! the database was described with. [`build`] fills such a directory from images, resumably;
//! [`Locator`] answers queries: image -> local features -> descriptor -> top-N places -> estimate.

pub mod artefact;
pub mod build;
pub mod locator;

pub use build::{add_descriptors, add_images, BuildOptions, BuildProgress, BuildReport};
pub use locator::{Located, Locator, LocatorOptions, Match, Rerank, Timings};
