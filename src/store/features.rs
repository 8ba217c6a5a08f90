//! Refinement features (`skyfix features`): each epoch's grid and its blocks of SIFT
//! features. The codec of a block lives with the stage that makes and reads them
//! (`localize::refine::stored`); this module stores and fetches the bytes.

use std::collections::HashSet;

use rusqlite::{params, OptionalExtension};
use serde::Serialize;

use super::Store;
use crate::error::Result;

/// One epoch's feature grid (a row of `feature_grids`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FeatureGrid {
    #[serde(skip)]
    pub epoch_id: i64,
    pub epoch: String,
    /// Web Mercator metres per grid pixel.
    pub merc_px: f64,
    pub block_px: u32,
    pub margin_px: u32,
    pub margin_m: f64,
    pub detector: String,
    /// Block range, inclusive: bx0, by0, bx1, by1.
    pub blocks: [i64; 4],
    pub complete: bool,
}

impl FeatureGrid {
    /// Blocks in the range.
    pub fn block_count(&self) -> u64 {
        let [x0, y0, x1, y1] = self.blocks;
        ((x1 - x0 + 1).max(0) * (y1 - y0 + 1).max(0)) as u64
    }

    /// Ground metres per grid pixel at the middle of its block range.
    pub fn res_m(&self) -> f64 {
        let b = f64::from(self.block_px) * self.merc_px;
        let y = -(self.blocks[1] + self.blocks[3] + 1) as f64 / 2.0 * b;
        self.merc_px * crate::geo::from_mercator(0.0, y).0.to_radians().cos()
    }

    /// The Web Mercator box (min_x, min_y, max_x, max_y) a grid covers for tiles whose
    /// centres lie in `tiles`: the box widened by `margin_m` ground metres.
    pub fn reach(&self, tiles: &crate::geo::BBox) -> [f64; 4] {
        let lat = (tiles.min_lat + tiles.max_lat) / 2.0;
        let reach = self.margin_m / lat.to_radians().cos();
        let (ax, ay) = crate::geo::to_mercator(tiles.min_lat, tiles.min_lon);
        let (bx, by) = crate::geo::to_mercator(tiles.max_lat, tiles.max_lon);
        [ax - reach, ay - reach, bx + reach, by + reach]
    }

    /// The range of blocks (bx0, by0, bx1, by1) holding any of the Web Mercator box `merc`;
    /// an empty range (bx1 < bx0) for an empty box.
    pub fn blocks_of(&self, merc: [f64; 4]) -> [i64; 4] {
        if !(merc[0] < merc[2] && merc[1] < merc[3]) {
            return [0, 0, -1, -1];
        }
        let b = f64::from(self.block_px) * self.merc_px;
        [
            (merc[0] / b).floor() as i64,
            (-merc[3] / b).floor() as i64,
            (merc[2] / b).floor() as i64,
            (-merc[1] / b).floor() as i64,
        ]
    }

    /// Epoch id and block range (bx0, by0, bx1, by1) as the parameters ?1..?5 of a query on
    /// the blocks in range (`bx BETWEEN ?2 AND ?4 AND by BETWEEN ?3 AND ?5`).
    fn range_params(&self) -> [i64; 5] {
        let [x0, y0, x1, y1] = self.blocks;
        [self.epoch_id, x0, y0, x1, y1]
    }

    /// The same grid made by the same settings (resolution, layout, detector): its blocks
    /// can be kept. The range may differ (a gallery that grew).
    pub fn same_settings(&self, o: &FeatureGrid) -> bool {
        self.epoch_id == o.epoch_id
            && (self.merc_px - o.merc_px).abs() <= 1e-9 * o.merc_px
            && self.block_px == o.block_px
            && self.margin_px == o.margin_px
            && self.detector == o.detector
    }
}

/// How many features and bytes an epoch's blocks hold.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct FeatureCounts {
    pub blocks: u64,
    pub features: u64,
    pub bytes: u64,
}

/// A block's stored features: (bx, by, count, data).
pub type BlockRow = (i64, i64, u32, Vec<u8>);

/// Inserts or replaces the grid `g` in the main database's `feature_grids`, `complete` or
/// not.
fn write_grid(conn: &rusqlite::Connection, g: &FeatureGrid, complete: bool) -> Result<()> {
    conn.execute(
        "INSERT INTO main.feature_grids (epoch_id, merc_px, block_px, margin_px, margin_m,
                 detector, bx0, by0, bx1, by1, complete)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)
             ON CONFLICT (epoch_id) DO UPDATE SET merc_px = excluded.merc_px,
                 block_px = excluded.block_px, margin_px = excluded.margin_px,
                 margin_m = excluded.margin_m, detector = excluded.detector,
                 bx0 = excluded.bx0, by0 = excluded.by0, bx1 = excluded.bx1,
                 by1 = excluded.by1, complete = excluded.complete",
        params![
            g.epoch_id,
            g.merc_px,
            g.block_px,
            g.margin_px,
            g.margin_m,
            g.detector,
            g.blocks[0],
            g.blocks[1],
            g.blocks[2],
            g.blocks[3],
            complete
        ],
    )?;
    Ok(())
}

fn grid_from_row(r: &rusqlite::Row) -> rusqlite::Result<FeatureGrid> {
    Ok(FeatureGrid {
        epoch_id: r.get(0)?,
        epoch: r.get(1)?,
        merc_px: r.get(2)?,
        block_px: r.get(3)?,
        margin_px: r.get(4)?,
        margin_m: r.get(5)?,
        detector: r.get(6)?,
        blocks: [r.get(7)?, r.get(8)?, r.get(9)?, r.get(10)?],
        complete: r.get::<_, i64>(11)? != 0,
    })
}

const GRID_COLUMNS: &str = "g.epoch_id, e.label, g.merc_px, g.block_px, g.margin_px, g.margin_m,
    g.detector, g.bx0, g.by0, g.bx1, g.by1, g.complete";

impl Store {
    /// Every epoch's feature grid, by epoch id.
    pub fn feature_grids(&self) -> Result<Vec<FeatureGrid>> {
        let mut st = self.conn.prepare(&format!(
            "SELECT {GRID_COLUMNS} FROM feature_grids g JOIN epochs e ON e.id = g.epoch_id
             ORDER BY g.epoch_id"
        ))?;
        let v = st
            .query_map([], grid_from_row)?
            .collect::<rusqlite::Result<Vec<_>>>()?;
        Ok(v)
    }

    /// The bounding box (lat/lon of centres) of an epoch's tiles and their widest width.
    pub fn epoch_tile_extent(&self, epoch_id: i64) -> Result<Option<(crate::geo::BBox, f64)>> {
        let r = self.conn.query_row(
            "SELECT min(lat), min(lon), max(lat), max(lon), max(width_m) FROM tiles
             WHERE epoch_id = ?1",
            [epoch_id],
            |r| {
                Ok((
                    r.get::<_, Option<f64>>(0)?,
                    r.get::<_, Option<f64>>(1)?,
                    r.get::<_, Option<f64>>(2)?,
                    r.get::<_, Option<f64>>(3)?,
                    r.get::<_, Option<f64>>(4)?,
                ))
            },
        )?;
        Ok(match r {
            (Some(a), Some(b), Some(c), Some(d), Some(w)) => Some((
                crate::geo::BBox {
                    min_lat: a,
                    min_lon: b,
                    max_lat: c,
                    max_lon: d,
                },
                w,
            )),
            _ => None,
        })
    }

    /// Records `g` as its epoch's grid. A grid of other settings is replaced with its
    /// blocks (the caller decides whether that is allowed); one of the same settings keeps
    /// its blocks, takes the new range, and is complete again only when every block of the
    /// range is there.
    pub fn set_feature_grid(&mut self, g: &FeatureGrid) -> Result<()> {
        let tx = self.conn.transaction()?;
        let old = tx
            .query_row(
                &format!(
                    "SELECT {GRID_COLUMNS} FROM feature_grids g JOIN epochs e ON e.id = g.epoch_id
                     WHERE g.epoch_id = ?1"
                ),
                [g.epoch_id],
                grid_from_row,
            )
            .optional()?;
        if old.as_ref().is_some_and(|o| !o.same_settings(g)) {
            tx.execute(
                "DELETE FROM feature_blocks WHERE epoch_id = ?1",
                [g.epoch_id],
            )?;
        }
        write_grid(&tx, g, false)?;
        tx.commit()?;
        Ok(())
    }

    /// Drops every stored block of an epoch (its features are made anew).
    pub fn clear_feature_blocks(&mut self, epoch_id: i64) -> Result<()> {
        self.conn
            .execute("DELETE FROM feature_blocks WHERE epoch_id = ?1", [epoch_id])?;
        Ok(())
    }

    /// The blocks of an epoch already stored.
    pub fn feature_blocks_done(&self, epoch_id: i64) -> Result<HashSet<(i64, i64)>> {
        let mut st = self
            .conn
            .prepare("SELECT bx, by FROM feature_blocks WHERE epoch_id = ?1")?;
        let v = st
            .query_map([epoch_id], |r| Ok((r.get(0)?, r.get(1)?)))?
            .collect::<rusqlite::Result<HashSet<_>>>()?;
        Ok(v)
    }

    /// Stores blocks of an epoch in one transaction; with `complete`, marks its grid
    /// complete in the same one.
    pub fn write_feature_blocks(
        &mut self,
        epoch_id: i64,
        rows: &[BlockRow],
        complete: bool,
    ) -> Result<()> {
        let tx = self.conn.transaction()?;
        {
            let mut ins = tx.prepare(
                "INSERT OR REPLACE INTO feature_blocks (epoch_id, bx, by, count, data)
                 VALUES (?1, ?2, ?3, ?4, ?5)",
            )?;
            for (bx, by, n, data) in rows {
                ins.execute(params![epoch_id, bx, by, n, data])?;
            }
        }
        if complete {
            tx.execute(
                "UPDATE feature_grids SET complete = 1 WHERE epoch_id = ?1",
                [epoch_id],
            )?;
        }
        tx.commit()?;
        Ok(())
    }

    /// One block's stored features (count, data), None when it is not stored.
    pub fn feature_block(&self, epoch_id: i64, bx: i64, by: i64) -> Result<Option<(u32, Vec<u8>)>> {
        Ok(self
            .conn
            .prepare_cached(
                "SELECT count, data FROM feature_blocks WHERE epoch_id = ?1 AND bx = ?2 AND by = ?3",
            )?
            .query_row(params![epoch_id, bx, by], |r| Ok((r.get(0)?, r.get(1)?)))
            .optional()?)
    }

    /// Blocks, features and bytes stored for an epoch inside its grid's range.
    pub fn feature_counts(&self, g: &FeatureGrid) -> Result<FeatureCounts> {
        Ok(self.conn.query_row(
            "SELECT count(*), coalesce(sum(count), 0), coalesce(sum(length(data)), 0)
             FROM feature_blocks WHERE epoch_id = ?1 AND bx BETWEEN ?2 AND ?4
             AND by BETWEEN ?3 AND ?5",
            g.range_params(),
            |r| {
                Ok(FeatureCounts {
                    blocks: r.get::<_, i64>(0)? as u64,
                    features: r.get::<_, i64>(1)? as u64,
                    bytes: r.get::<_, i64>(2)? as u64,
                })
            },
        )?)
    }
}

/// Copies the feature grids of `src` (an attached gallery) for the epochs of the copy in
/// `tx`, each with the blocks its copied tiles reach ([`FeatureGrid::reach`]); the number of
/// blocks copied.
pub(super) fn copy_features(tx: &rusqlite::Transaction) -> Result<u64> {
    let grids = {
        let mut st = tx.prepare(&format!(
            "SELECT {GRID_COLUMNS} FROM src.feature_grids g JOIN src.epochs e ON e.id = g.epoch_id
             WHERE g.epoch_id IN (SELECT id FROM main.epochs) ORDER BY g.epoch_id"
        ))?;
        let v = st
            .query_map([], grid_from_row)?
            .collect::<rusqlite::Result<Vec<_>>>()?;
        v
    };
    let mut copied = 0;
    for mut g in grids {
        let extent = tx.query_row(
            "SELECT min(lat), min(lon), max(lat), max(lon) FROM main.tiles WHERE epoch_id = ?1",
            [g.epoch_id],
            |r| {
                Ok(crate::geo::BBox {
                    min_lat: r.get(0)?,
                    min_lon: r.get(1)?,
                    max_lat: r.get(2)?,
                    max_lon: r.get(3)?,
                })
            },
        )?;
        let [x0, y0, x1, y1] = g.blocks_of(g.reach(&extent));
        let [a0, b0, a1, b1] = g.blocks;
        g.blocks = [x0.max(a0), y0.max(b0), x1.min(a1), y1.min(b1)];
        write_grid(tx, &g, g.complete)?;
        copied += tx.execute(
            "INSERT INTO main.feature_blocks (epoch_id, bx, by, count, data)
             SELECT epoch_id, bx, by, count, data FROM src.feature_blocks
             WHERE epoch_id = ?1 AND bx BETWEEN ?2 AND ?4 AND by BETWEEN ?3 AND ?5",
            g.range_params(),
        )? as u64;
    }
    Ok(copied)
}
