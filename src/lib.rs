//! skyfix: GNSS-free UAV self-positioning by matching down-looking photos against galleries
//! of satellite tiles, after DenseUAV ("Vision-Based UAV Self-Positioning in Low-Altitude
//! Urban Environments").
//!
//! The library has no command line in it: the `skyfix` binary (`src/main.rs`, `src/cli/`)
//! parses flags and prints. Data flows one way through the modules:
//!
//! 1. [`geo`] (Web Mercator, ground metres) and [`error`], used by everything below;
//! 2. [`mosaic`]: GDAL datasets, footprints, warped window reads (`inspect`: opening a
//!    mosaic; `warp`: GDAL's warper; `resample`: skyfix's own cubic rows; `window`: the
//!    window cut, by either);
//! 3. [`grid`]: where tiles go (centres on a metre grid, scales, footprints);
//! 4. [`store`]: the gallery database (the only module that speaks SQL);
//! 5. [`imagery`]: image helpers and the query-set type shared by the readers below;
//! 6. [`build`] (tiles cut from mosaics) and [`denseuav`] (a pre-cut dataset), both writing
//!    through `store::writer`;
//! 7. [`embed`]: model manifests, the ONNX Runtime session, gallery embedding;
//!    [`adapt`]: a model fitted to the region from the gallery's own epochs;
//! 8. [`index`]: the in-memory vector matrix and its exact top-k scan;
//! 9. [`localize`]: query preparation, strategies, fusion, refinement, tracking;
//! 10. [`eval`]: metrics, query sets, reports and plots;
//! 11. [`export`]: map tile pyramids (MBTiles, GeoPackage, XYZ) and onboard galleries;
//! 12. [`geotag`]: a located flight written where photogrammetry tools read positions;
//!     `serve` (feature `serve`): the onboard server, fixes to the autopilot over MAVLink.
//!
//! Beside the flow: [`named`] (closed sets of names shared by flags and JSON), [`progress`]
//! (progress reporting for long calls), [`interrupt`] (cooperative Ctrl-C), [`outfile`]
//! (outputs that appear whole or not at all), [`input`] (bounded reads of every file skyfix
//! is given), [`value`] (one validation for numbers and labels, given or stored) and
//! [`json`] (JSON numbers as skyfix prints them).

pub mod adapt;
pub mod build;
pub mod denseuav;
pub mod embed;
pub mod error;
pub mod eval;
pub mod export;
pub mod geo;
pub mod geotag;
pub mod grid;
pub mod imagery;
pub mod index;
pub mod input;
pub mod interrupt;
pub mod json;
pub mod localize;
pub mod mosaic;
pub mod named;
pub mod outfile;
pub mod progress;
#[cfg(feature = "serve")]
pub mod serve;
pub mod store;
#[cfg(test)]
mod testutil;
pub mod value;

pub use error::{Error, Result};
