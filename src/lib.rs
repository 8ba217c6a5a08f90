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
//! 6. [`build`](mod@build) (tiles cut from mosaics; `plan`: the zoom and totals before) and
//!    [`denseuav`] (a pre-cut dataset), both writing through `store::writer`;
//! 7. [`embed`]: model manifests, ONNX Runtime sessions (`runtime`), pre-processing and
//!    pooling (`pooling`), gallery embedding;
//!    [`adapt`]: a model fitted to the region from the gallery's own epochs;
//! 8. [`index`]: the in-memory vector matrix and its exact top-k scan;
//! 9. [`localize`]: query preparation, strategies, the fix (`fix`: what is asked and
//!    answered; `finish`: ranking to fix), fusion, verification, refinement (`refine/`:
//!    features, windows, fits, the pass over candidates), accuracy, tracking;
//! 10. [`eval`]: metrics, query sets, reports and plots;
//! 11. [`export`](mod@export): map tile pyramids (MBTiles, GeoPackage, XYZ) and onboard
//!     galleries;
//! 12. [`geotag`]: a located flight written where photogrammetry tools read positions;
//!     `serve` (feature `serve`): the onboard server (`engine`: frames to fixes; `routes`:
//!     HTTP), fixes to the autopilot over MAVLink.
//!
//! Beside the flow: [`named`] (closed sets of names shared by flags and JSON), [`progress`]
//! (progress reporting for long calls), [`interrupt`] (cooperative Ctrl-C), [`outfile`]
//! (outputs that appear whole or not at all), [`input`] (bounded reads of every file skyfix
//! is given), [`value`] (one validation for numbers and labels, given or stored) and
//! [`json`] (JSON numbers as skyfix prints them).
//!
//! The types a program embedding skyfix starts from are at the crate root: a [`Gallery`]
//! (the database), a [`Locator`] over it, the [`Fix`] it answers with, a [`Track`] of
//! fixes over a flight, and [`build()`] and [`export()`] with their options.
//!
//! ```no_run
//! use skyfix::{Gallery, LocateOptions, Locator};
//!
//! let gallery = Gallery::open_read("brighton.sqlite".as_ref())?;
//! let mut locator = Locator::open(&gallery, None)?;
//! let fix = locator.locate("DJI_0018.JPG".as_ref(), None, &LocateOptions::default())?;
//! println!(
//!     "{:.6},{:.6} within {:.1} m (1 sigma), integrity {}",
//!     fix.lat, fix.lon, fix.error_m, fix.accuracy.integrity
//! );
//! # Ok::<(), skyfix::Error>(())
//! ```

// The module docs name their internals too (`cargo doc --document-private-items`).
#![allow(rustdoc::private_intra_doc_links)]
// Every type the public API hands out can be named by its user.
#![warn(unnameable_types)]

pub mod adapt;
pub mod build;
pub mod catalog;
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

pub use build::{build, BuildOptions, BuildReport};
pub use error::{Error, ErrorKind, Result};
pub use export::{export, ExportOptions, ExportReport};
pub use localize::track::{Track, TrackFix, TrackOptions};
pub use localize::{Fix, LocateOptions, Locator};

/// A gallery: the SQLite database of tiles, embeddings and features a [`Locator`] answers
/// from.
pub type Gallery = store::Store;
