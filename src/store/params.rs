//! The parameters fixed when a gallery is created (zoom, grid, tile sizes, encoding), their
//! one validation (shared by `build` and `import`), and their rows in the `gallery` table.

use rusqlite::{params, Connection, OptionalExtension};
use serde::{Deserialize, Serialize};

use super::Store;
use crate::error::{Error, Result};
use crate::geo;
use crate::grid::Grid;
use crate::imagery::TileFormat;
use crate::mosaic::Resampling;
use crate::named::Named;

/// Stored tile sides skyfix accepts, pixels.
pub const OUT_PX: std::ops::RangeInclusive<u32> = 16..=4096;
/// Tile sides at scale 1, pixels of the zoom.
pub const TILE_PX: std::ops::RangeInclusive<u32> = 1..=16384;

/// Refuses a zoom skyfix cannot cut (`--zoom`).
pub fn check_zoom(z: u8) -> Result<()> {
    if z > geo::MAX_ZOOM {
        return Err(Error::invalid(
            "zoom",
            z,
            format!("must be within 0..={}", geo::MAX_ZOOM),
        ));
    }
    Ok(())
}

/// Refuses a grid spacing that is not a positive number of metres (`--spacing-m`).
pub fn check_spacing(s: f64) -> Result<()> {
    if !(s.is_finite() && s > 0.0) {
        return Err(Error::invalid("spacing-m", s, "must be > 0"));
    }
    Ok(())
}

/// Refuses a stored tile size outside [`OUT_PX`] (`--out-px`).
pub fn check_out_px(px: u32) -> Result<()> {
    if !OUT_PX.contains(&px) {
        return Err(Error::invalid(
            "out-px",
            px,
            format!("must be within {}..={}", OUT_PX.start(), OUT_PX.end()),
        ));
    }
    Ok(())
}

/// Refuses a tile size outside [`TILE_PX`] (`--tile-px`).
pub fn check_tile_px(px: u32) -> Result<()> {
    if !TILE_PX.contains(&px) {
        return Err(Error::invalid(
            "tile-px",
            px,
            format!("must be within {}..={}", TILE_PX.start(), TILE_PX.end()),
        ));
    }
    Ok(())
}

/// Parameters fixed when a gallery is created; every later build must agree with them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GalleryParams {
    pub zoom: u8,
    pub spacing_m: f64,
    pub tile_px: u32,
    pub out_px: u32,
    pub format: TileFormat,
    pub resampling: Resampling,
    pub origin_lat: f64,
    pub origin_lon: f64,
}

impl GalleryParams {
    pub fn grid(&self) -> Grid {
        Grid {
            origin_lat: self.origin_lat,
            origin_lon: self.origin_lon,
            spacing_m: self.spacing_m,
        }
    }

    /// The one validation of a gallery's parameters.
    pub fn validate(&self) -> Result<()> {
        check_zoom(self.zoom)?;
        check_spacing(self.spacing_m)?;
        check_tile_px(self.tile_px)?;
        check_out_px(self.out_px)?;
        if !(self.origin_lat.abs() <= geo::MAX_LAT && self.origin_lon.abs() <= 180.0) {
            return Err(Error::invalid(
                "origin",
                format!("{},{}", self.origin_lat, self.origin_lon),
                "not a position inside Web Mercator's range",
            ));
        }
        Ok(())
    }

    fn to_pairs(self) -> Vec<(&'static str, String)> {
        vec![
            ("zoom", self.zoom.to_string()),
            ("spacing_m", self.spacing_m.to_string()),
            ("tile_px", self.tile_px.to_string()),
            ("out_px", self.out_px.to_string()),
            ("format", self.format.name().to_string()),
            ("resampling", self.resampling.gdal_name().to_string()),
            ("origin_lat", self.origin_lat.to_string()),
            ("origin_lon", self.origin_lon.to_string()),
        ]
    }
}

/// `gallery` key naming where a gallery's tiles came from (absent: cut from mosaics).
const SOURCE_KEY: &str = "source";
/// `gallery` key of the model queries use by default.
const DEFAULT_MODEL_KEY: &str = "default_model";

/// Reads one `gallery` value.
pub(super) fn get_value(conn: &Connection, key: &str) -> Result<Option<String>> {
    Ok(conn
        .query_row("SELECT value FROM gallery WHERE key = ?1", [key], |r| {
            r.get(0)
        })
        .optional()?)
}

/// Writes one `gallery` value.
pub(super) fn set_value(conn: &Connection, key: &str, value: &str) -> Result<()> {
    conn.execute(
        "INSERT OR REPLACE INTO gallery(key, value) VALUES (?1, ?2)",
        params![key, value],
    )?;
    Ok(())
}

/// Records the parameters of a new gallery (inside the caller's transaction), with the
/// source of its tiles when they are not cut from mosaics.
pub(super) fn set_params(conn: &Connection, p: &GalleryParams, source: Option<&str>) -> Result<()> {
    for (k, v) in p.to_pairs() {
        set_value(conn, k, &v)?;
    }
    if let Some(s) = source {
        set_value(conn, SOURCE_KEY, s)?;
    }
    Ok(())
}

/// Refuses to mix tiles of two sources in one gallery: tiles cut from mosaics (`source`
/// None) and a pre-cut dataset's (e.g. `denseuav`, whose tiles carry classes), either way.
pub(super) fn check_source(
    conn: &Connection,
    db: &std::path::Path,
    source: Option<&str>,
) -> Result<()> {
    let have = get_value(conn, SOURCE_KEY)?;
    if have.as_deref() == source {
        return Ok(());
    }
    let why = match (have, source) {
        (None, Some(s)) => format!("was built from mosaics; import {s} into a new database"),
        (Some(h), None) => format!(
            "was imported from {h} (pre-cut images with classes); build from mosaics into a new database"
        ),
        (Some(h), Some(s)) => format!("was imported from {h}; import {s} into a new database"),
        (None, None) => unreachable!("equal sources return early"),
    };
    Err(Error::gallery(db, why))
}

/// Makes `model` the gallery's default for queries (inside the caller's transaction).
pub(super) fn set_default_model(conn: &Connection, model: &str) -> Result<()> {
    set_value(conn, DEFAULT_MODEL_KEY, model)
}

impl Store {
    /// The gallery's fixed parameters, or None for a gallery nothing was built into yet.
    pub fn params(&self) -> Result<Option<GalleryParams>> {
        let get = |k: &str| get_value(&self.conn, k);
        let Some(zoom) = get("zoom")? else {
            return Ok(None);
        };
        let bad = |k: &str| Error::corrupt(&self.path, format!("corrupt gallery parameter {k}"));
        let num = |k: &str| -> Result<f64> {
            get(k)?
                .and_then(|v| v.parse::<f64>().ok())
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(k))
        };
        let int = |k: &str| -> Result<u32> {
            get(k)?
                .and_then(|v| v.parse::<u32>().ok())
                .ok_or_else(|| bad(k))
        };
        let p = GalleryParams {
            zoom: zoom.parse().map_err(|_| bad("zoom"))?,
            spacing_m: num("spacing_m")?,
            tile_px: int("tile_px")?,
            out_px: int("out_px")?,
            format: get("format")?
                .and_then(|f| TileFormat::parse(&f))
                .ok_or_else(|| bad("format"))?,
            resampling: get("resampling")?
                .and_then(|f| Resampling::parse(&f))
                .ok_or_else(|| bad("resampling"))?,
            origin_lat: num("origin_lat")?,
            origin_lon: num("origin_lon")?,
        };
        // Stored values are checked like user input, but leniently: older skyfix versions
        // accepted smaller stored tiles.
        let sane = p.zoom <= geo::MAX_ZOOM
            && p.spacing_m > 0.0
            && TILE_PX.contains(&p.tile_px)
            && (1..=*OUT_PX.end()).contains(&p.out_px)
            && p.origin_lat.abs() <= geo::MAX_LAT
            && p.origin_lon.abs() <= 180.0;
        if !sane {
            return Err(bad(
                "values (zoom, spacing, tile sizes or origin out of range)",
            ));
        }
        Ok(Some(p))
    }

    /// Refuses to add tiles of `source` (None: cut from mosaics) to a gallery that holds
    /// another source's (see [`check_source`]).
    pub fn check_source(&self, source: Option<&str>) -> Result<()> {
        if self.params()?.is_none() {
            return Ok(());
        }
        check_source(&self.conn, &self.path, source)
    }

    /// Where the gallery's tiles came from: None for mosaics, else e.g. `denseuav`.
    pub fn source(&self) -> Result<Option<String>> {
        get_value(&self.conn, SOURCE_KEY)
    }

    /// The model queries use when none is named.
    pub fn default_model(&self) -> Result<Option<String>> {
        get_value(&self.conn, DEFAULT_MODEL_KEY)
    }
}
