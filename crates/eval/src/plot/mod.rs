//! Figures of an evaluation, each written as PNG and SVG from one [`scene::Scene`].

pub mod chart;
pub mod grid;
pub mod outcome_map;
pub mod raster;
pub mod scene;
pub mod svg;
