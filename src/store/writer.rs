//! The one writer: batches of new tiles (and skipped cells) each committed in one
//! transaction, so a build killed at any moment leaves only whole batches behind.

use rusqlite::{params, Connection};

use crate::error::Result;
use crate::geo::BBox;

/// A tile ready to be stored.
#[derive(Debug, Clone)]
pub struct NewTile {
    pub epoch_id: i64,
    pub scale: f64,
    pub row: i64,
    pub col: i64,
    pub lat: f64,
    pub lon: f64,
    pub width_m: f64,
    pub z: u8,
    pub x: u32,
    pub y: u32,
    pub mosaic_id: i64,
    pub px: u32,
    pub format: &'static str,
    pub nodata: f64,
    pub image: Vec<u8>,
    pub bbox: BBox,
    /// Class label (DenseUAV sampling point), None for tiles cut from mosaics.
    pub class: Option<String>,
}

/// One outcome of cutting a grid cell.
#[derive(Debug, Clone)]
pub enum Record {
    Tile(NewTile),
    /// The cell was looked at and had more no-data than allowed.
    Skipped {
        epoch_id: i64,
        scale: f64,
        row: i64,
        col: i64,
        nodata: f64,
    },
}

/// Writes `batch` in one transaction. Cells already present are left as they are, so a
/// batch replayed after a crash adds nothing twice.
pub fn write_batch(conn: &mut Connection, batch: &[Record]) -> Result<()> {
    let tx = conn.transaction()?;
    {
        let mut tile = tx.prepare_cached(
            "INSERT OR IGNORE INTO tiles (epoch_id, scale, row, col, lat, lon, width_m, z, x, y,
                                          mosaic_id, px, format, nodata, image, class)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16)",
        )?;
        let mut rtree = tx.prepare_cached(
            "INSERT INTO tiles_rtree (id, min_lon, max_lon, min_lat, max_lat)
             VALUES (?1, ?2, ?3, ?4, ?5)",
        )?;
        let mut skip = tx.prepare_cached(
            "INSERT OR IGNORE INTO skipped (epoch_id, scale, row, col, nodata)
             VALUES (?1, ?2, ?3, ?4, ?5)",
        )?;
        for r in batch {
            match r {
                Record::Tile(t) => {
                    let n = tile.execute(params![
                        t.epoch_id,
                        t.scale,
                        t.row,
                        t.col,
                        t.lat,
                        t.lon,
                        t.width_m,
                        t.z,
                        t.x,
                        t.y,
                        t.mosaic_id,
                        t.px,
                        t.format,
                        t.nodata,
                        t.image,
                        t.class
                    ])?;
                    if n == 1 {
                        let id = tx.last_insert_rowid();
                        rtree.execute(params![
                            id,
                            t.bbox.min_lon,
                            t.bbox.max_lon,
                            t.bbox.min_lat,
                            t.bbox.max_lat
                        ])?;
                    }
                }
                Record::Skipped {
                    epoch_id,
                    scale,
                    row,
                    col,
                    nodata,
                } => {
                    skip.execute(params![epoch_id, scale, row, col, nodata])?;
                }
            }
        }
    }
    tx.commit()?;
    Ok(())
}
