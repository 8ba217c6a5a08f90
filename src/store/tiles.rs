//! Tiles: listings, images, and the per-tile metadata other stages ask for.

use std::collections::HashMap;

use rusqlite::OptionalExtension;
use serde::Serialize;

use super::Store;
use crate::error::{Error, Result};

/// Which tiles a listing returns.
#[derive(Debug, Default, Clone)]
pub struct TileFilter {
    pub epoch: Option<String>,
    pub scale: Option<f64>,
}

/// One tile's metadata (everything but the image).
#[derive(Debug, Clone, Serialize)]
pub struct TileRow {
    pub id: i64,
    pub epoch: String,
    pub scale: f64,
    pub lat: f64,
    pub lon: f64,
    pub width_m: f64,
    pub px: u32,
    pub z: u8,
    pub x: u32,
    pub y: u32,
    pub row: i64,
    pub col: i64,
    pub mosaic: String,
    pub format: String,
    pub nodata: f64,
}

/// One scale of the gallery: a tile's ground width and the latitude it was measured at.
#[derive(Debug, Clone, Copy)]
pub struct ScaleWidth {
    pub scale: f64,
    pub width_m: f64,
    pub lat: f64,
}

/// A tile's id, grid cell and centre.
#[derive(Debug, Clone, Copy)]
pub struct TileCell {
    pub id: i64,
    pub row: i64,
    pub col: i64,
    pub lat: f64,
    pub lon: f64,
}

impl Store {
    /// Streams every tile's metadata, ordered by id, to `f`.
    pub fn for_each_tile(
        &self,
        filter: &TileFilter,
        mut f: impl FnMut(TileRow) -> Result<()>,
    ) -> Result<()> {
        let mut sql = String::from(
            "SELECT t.id, e.label, t.scale, t.lat, t.lon, t.width_m, t.px, t.z, t.x, t.y,
                    t.row, t.col, m.path, t.format, t.nodata
             FROM tiles t JOIN epochs e ON e.id = t.epoch_id JOIN mosaics m ON m.id = t.mosaic_id
             WHERE 1=1",
        );
        let mut args: Vec<rusqlite::types::Value> = Vec::new();
        if let Some(e) = &filter.epoch {
            sql.push_str(" AND e.label = ?");
            args.push(e.clone().into());
        }
        if let Some(s) = filter.scale {
            sql.push_str(" AND abs(t.scale - ?) < 1e-9");
            args.push(s.into());
        }
        sql.push_str(" ORDER BY t.id");
        let mut st = self.conn.prepare(&sql)?;
        let mut rows = st.query(rusqlite::params_from_iter(args))?;
        while let Some(r) = rows.next()? {
            f(TileRow {
                id: r.get(0)?,
                epoch: r.get(1)?,
                scale: r.get(2)?,
                lat: r.get(3)?,
                lon: r.get(4)?,
                width_m: r.get(5)?,
                px: r.get(6)?,
                z: r.get(7)?,
                x: r.get(8)?,
                y: r.get(9)?,
                row: r.get(10)?,
                col: r.get(11)?,
                mosaic: r.get(12)?,
                format: r.get(13)?,
                nodata: r.get(14)?,
            })?;
        }
        Ok(())
    }

    /// The encoded image of tile `id` and its format.
    pub fn tile_image(&self, id: i64) -> Result<(Vec<u8>, String)> {
        self.conn
            .prepare_cached("SELECT image, format FROM tiles WHERE id = ?1")?
            .query_row([id], |r| Ok((r.get(0)?, r.get(1)?)))
            .optional()?
            .ok_or_else(|| {
                Error::NotFound(format!("no tile with id {id} in {}", self.path.display()))
            })
    }

    /// Number of tiles.
    pub fn tile_count(&self) -> Result<i64> {
        Ok(self
            .conn
            .query_row("SELECT count(*) FROM tiles", [], |r| r.get(0))?)
    }

    /// Class labels of the tiles that have one (DenseUAV imports), by tile id.
    pub fn tile_classes(&self) -> Result<HashMap<i64, String>> {
        let mut st = self
            .conn
            .prepare("SELECT id, class FROM tiles WHERE class IS NOT NULL")?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// Every tile's id and centre, by id.
    pub fn tile_centres(&self) -> Result<Vec<(i64, f64, f64)>> {
        let mut st = self
            .conn
            .prepare("SELECT id, lat, lon FROM tiles ORDER BY id")?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// A tile's grid cell (row, col).
    pub fn tile_cell(&self, id: i64) -> Result<(i64, i64)> {
        self.conn
            .query_row("SELECT row, col FROM tiles WHERE id = ?1", [id], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })
            .optional()?
            .ok_or_else(|| Error::NotFound(format!("no tile {id} in {}", self.path.display())))
    }

    /// Every tile's id, grid cell (row, col) and centre, by id.
    pub fn tile_cells(&self) -> Result<Vec<TileCell>> {
        let mut st = self
            .conn
            .prepare("SELECT id, row, col, lat, lon FROM tiles ORDER BY id")?;
        let rows = st.query_map([], |r| {
            Ok(TileCell {
                id: r.get(0)?,
                row: r.get(1)?,
                col: r.get(2)?,
                lat: r.get(3)?,
                lon: r.get(4)?,
            })
        })?;
        Ok(rows.collect::<rusqlite::Result<_>>()?)
    }

    /// Each scale's ground width, read off the first tile of the scale (by id); a width or
    /// latitude no skyfix writes is an error naming the gallery.
    pub fn scale_widths(&self) -> Result<Vec<ScaleWidth>> {
        let mut st = self.conn.prepare(
            "SELECT scale, width_m, lat FROM tiles
             WHERE id IN (SELECT min(id) FROM tiles GROUP BY scale) ORDER BY scale",
        )?;
        let rows = st.query_map([], |r| {
            Ok(ScaleWidth {
                scale: r.get(0)?,
                width_m: r.get(1)?,
                lat: r.get(2)?,
            })
        })?;
        let widths: Vec<ScaleWidth> = rows.collect::<rusqlite::Result<_>>()?;
        if let Some(w) = widths
            .iter()
            .find(|w| !(w.width_m > 0.0 && w.width_m < 1e7 && w.scale > 0.0 && w.lat.abs() <= 90.0))
        {
            return Err(Error::gallery(
                &self.path,
                format!(
                    "corrupt tile of scale {}: width {} m at latitude {}",
                    w.scale, w.width_m, w.lat
                ),
            ));
        }
        Ok(widths)
    }
}
