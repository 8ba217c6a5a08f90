//! Mosaics: GDAL datasets of georeferenced imagery, their footprints, and warped window reads.
//!
//! A gallery tile is `GDALWarp`'s (the library form of `gdalwarp`) cut into an in-memory
//! dataset in EPSG:3857 with the tile's exact Mercator bounds and output size: a tile equals
//! `gdalwarp -t_srs EPSG:3857 -te ... -ts N N -r cubic -dstalpha` of the same square, to the
//! rounding where skyfix resamples it itself ([`cut_window`], which gallery tiles and
//! refinement windows are cut by; [`warp_affine`] for query squares), faster. Sources are
//! read block by block by GDAL, so memory does not grow with the mosaic's size.
//!
//! The files, by concern: `inspect` (opening and validating a mosaic), `warp` (GDAL's warper
//! and the datasets each thread keeps open), `resample` (skyfix's own cubic rows) and `window`
//! ([`cut_window`]: which of the two cuts a window).

use std::path::PathBuf;
use std::sync::Once;

use crate::error::Result;

mod inspect;
mod resample;
mod warp;
mod window;

pub use inspect::{inspect, MosaicInfo};
pub use resample::warp_affine;
pub use warp::{warp_image, warp_rotated, warp_window};
pub use window::cut_window;

static INIT: Once = Once::new();

/// One-time GDAL set-up: silence GDAL's own stderr printing (errors reach the user through
/// our messages) and bound GDAL's block cache so memory stays flat on huge mosaics.
pub fn init_gdal() {
    INIT.call_once(|| {
        gdal::config::set_error_handler(|_, _, _| {});
        if std::env::var_os("GDAL_CACHEMAX").is_none() {
            let _ = gdal::config::set_config_option("GDAL_CACHEMAX", "256");
        }
    });
}

fn gdal_msg(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// A pixel of the `--fill-rgb` colour counts as no-data.
fn is_fill(px: [u8; 3], fill: Option<[u8; 3]>) -> bool {
    fill == Some(px)
}

/// GDAL resampling for tile cutting.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resampling {
    Nearest,
    Bilinear,
    Cubic,
    Lanczos,
    Average,
}

crate::named_enum!(Resampling {
    Nearest => "nearest",
    Bilinear => "bilinear",
    Cubic => "cubic",
    Lanczos => "lanczos",
    Average => "average",
});

impl Resampling {
    pub fn gdal_name(self) -> &'static str {
        match self {
            Resampling::Nearest => "near",
            Resampling::Bilinear => "bilinear",
            Resampling::Cubic => "cubic",
            Resampling::Lanczos => "lanczos",
            Resampling::Average => "average",
        }
    }

    /// Its GDAL name (as stored in a gallery) or its own name.
    pub fn parse(s: &str) -> Option<Self> {
        use crate::named::Named;
        Self::ALL
            .iter()
            .copied()
            .find(|r| r.gdal_name() == s || r.name().eq_ignore_ascii_case(s))
    }
}

/// A north-up RGB window cut from one or more mosaics, with its validity mask.
pub struct Window {
    pub size: usize,
    /// `size*size*3` bytes, row-major RGB.
    pub rgb: Vec<u8>,
    /// `size*size` flags: the pixel came from valid source data.
    pub valid: Vec<bool>,
}

impl Window {
    /// Share of pixels that are no-data.
    pub fn nodata_fraction(&self) -> f64 {
        let bad = self.valid.iter().filter(|v| !**v).count();
        bad as f64 / self.valid.len() as f64
    }
}

/// Drops this thread's cached GDAL handles.
pub fn close_thread_datasets() {
    warp::OPEN.with(|o| o.borrow_mut().clear());
    window::GRIDS.with(|g| g.borrow_mut().clear());
}

/// The arguments and result [`warp_window`] and [`cut_window`] share (sources, Web Mercator
/// bounds, size, resampling, colour bands, fill colour, threads), for code that takes either.
pub type Cut = fn(
    &[PathBuf],
    [f64; 4],
    usize,
    Resampling,
    [usize; 3],
    Option<[u8; 3]>,
    usize,
) -> Result<Window>;

#[cfg(test)]
mod tests {
    use super::*;

    /// The mean and the largest difference, in levels, between two windows' colour values
    /// over `a`'s valid pixels (there must be some).
    pub(super) fn level_diffs(a: &Window, b: &Window) -> (f64, i32) {
        let diffs: Vec<i32> = (0..a.rgb.len())
            .filter(|&i| a.valid[i / 3])
            .map(|i| (i32::from(a.rgb[i]) - i32::from(b.rgb[i])).abs())
            .collect();
        assert!(!diffs.is_empty(), "no valid pixels");
        let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
        (mean, diffs.iter().copied().max().unwrap())
    }
}
