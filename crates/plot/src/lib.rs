//! Figures without a plotting stack: a [`scene::Scene`] of shapes, text and images is rendered to
//! PNG ([`raster`], with the 8x8 bitmap font compiled in — no system fonts) and to SVG ([`svg`]);
//! [`chart`] draws line charts with axes, ticks and a legend on it.

pub mod chart;
pub mod raster;
pub mod scene;
pub mod svg;

pub use scene::{Anchor, Rgb, Scene};
