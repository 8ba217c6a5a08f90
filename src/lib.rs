//! skyfix: GNSS-free UAV self-positioning by matching down-looking photos against galleries
//! of satellite tiles, after DenseUAV ("Vision-Based UAV Self-Positioning in Low-Altitude
//! Urban Environments").
//!
//! Data flows one way through the modules: [`mosaic`] (GDAL reads) -> [`grid`] (where tiles
//! go) -> [`build`] (cutting) -> [`store`] (SQLite).

pub mod build;
pub mod cli;
pub mod denseuav;
pub mod embed;
pub mod error;
pub mod eval;
pub mod export;
pub mod geo;
pub mod grid;
pub mod index;
pub mod localize;
pub mod mosaic;
pub mod outfile;
pub mod store;

pub use error::{Error, Result};
