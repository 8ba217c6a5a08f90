//! The one gallery writer, shared by `build` (tiles cut from mosaics) and `import` (pre-cut
//! datasets): it records the parameters of a new gallery, registers epochs and their
//! mosaics, tells which grid cells are already done, and commits batches of new tiles (and
//! skipped cells) each in one transaction, so a write killed at any moment leaves only
//! whole batches behind and a rerun resumes.

use std::collections::HashSet;
use std::path::Path;

use rusqlite::params;

use super::params::{check_source, set_params};
use super::shard::{check_stamp, write_stamp, ShardStamp};
use super::{remove_files, GalleryParams, Store};
use crate::error::{Error, Result};
use crate::geo::BBox;
use crate::imagery::TileFormat;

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
    pub format: TileFormat,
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

/// A source image of an epoch: a georeferenced mosaic, or a pre-cut image (empty `srs`,
/// its bbox the point it shows).
#[derive(Debug, Clone)]
pub struct NewMosaic {
    pub path: String,
    pub srs: String,
    pub width: u64,
    pub height: u64,
    pub bbox: BBox,
}

/// How a build decides which cells of an epoch to skip. It is recorded with the epoch, so a
/// later build of the same epoch with other values is refused instead of mixing two rules.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SkipRule {
    pub max_nodata: f64,
    pub fill_rgb: Option<[u8; 3]>,
}

/// An epoch and its sources.
#[derive(Debug, Clone)]
pub struct NewEpoch {
    pub label: String,
    pub mosaics: Vec<NewMosaic>,
    /// The build's skip rule (None for pre-cut imports, which skip nothing).
    pub skip_rule: Option<SkipRule>,
    /// How accurately its imagery is georeferenced (CE95, metres), when the build states
    /// it: it replaces a stored value; None leaves the stored one (or NULL) alone.
    pub map_accuracy_m: Option<f64>,
}

/// Ids of the registered epochs and of each epoch's mosaics, in the order given.
#[derive(Debug, Clone)]
pub struct Registered {
    pub epoch_ids: Vec<i64>,
    pub mosaic_ids: Vec<Vec<i64>>,
}

/// A gallery open for writing tiles.
pub struct GalleryWriter {
    store: Store,
    /// The file did not exist before this writer created it.
    created: bool,
}

impl GalleryWriter {
    /// Opens (or creates) the gallery at `db` and registers, in one transaction, the
    /// parameters (a new gallery only; `source` marks pre-cut imports, `stamp` a plan's
    /// shard, checked against an existing gallery's), the epochs (with
    /// their skip rules and stated map accuracies) and their mosaics. A new gallery whose
    /// registration fails is removed again.
    pub fn open(
        db: &Path,
        params: &GalleryParams,
        source: Option<&str>,
        stamp: Option<&ShardStamp>,
        epochs: &[NewEpoch],
    ) -> Result<(GalleryWriter, Registered)> {
        let created = !Store::check(db)?;
        let mut store = Store::open_write(db)?;
        match register(&mut store, params, source, stamp, epochs) {
            Ok(ids) => Ok((GalleryWriter { store, created }, ids)),
            Err(e) => {
                drop(store);
                if created {
                    remove_files(db);
                }
                Err(e)
            }
        }
    }

    /// True when this writer created the gallery file.
    pub fn created(&self) -> bool {
        self.created
    }

    /// (scale bits, row, col) of every cell of an epoch already handled (a tile or a
    /// skipped cell).
    pub fn done_cells(&self, epoch_id: i64) -> Result<HashSet<(u64, i64, i64)>> {
        let mut set = HashSet::new();
        for sql in [
            "SELECT scale, row, col FROM tiles WHERE epoch_id = ?1",
            "SELECT scale, row, col FROM skipped WHERE epoch_id = ?1",
        ] {
            let mut st = self.store.conn.prepare(sql)?;
            let rows = st.query_map([epoch_id], |r| {
                Ok((r.get::<_, f64>(0)?.to_bits(), r.get(1)?, r.get(2)?))
            })?;
            for r in rows {
                set.insert(r?);
            }
        }
        Ok(set)
    }

    /// Writes `batch` in one transaction; returns, per record, whether this call stored it.
    /// Cells already present (a batch replayed after a crash, or a concurrent build's) are
    /// left as they are and count as not stored.
    pub fn write_batch(&mut self, batch: &[Record]) -> Result<Vec<bool>> {
        let mut stored = Vec::with_capacity(batch.len());
        let tx = self.store.conn.transaction()?;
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
                            crate::named::Named::name(t.format),
                            t.nodata,
                            t.image,
                            t.class
                        ])?;
                        stored.push(n == 1);
                        if n == 1 {
                            let b = &t.bbox;
                            rtree.execute(params![
                                tx.last_insert_rowid(),
                                b.min_lon,
                                b.max_lon,
                                b.min_lat,
                                b.max_lat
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
                        let n = skip.execute(params![epoch_id, scale, row, col, nodata])?;
                        stored.push(n == 1);
                    }
                }
            }
        }
        tx.commit()?;
        Ok(stored)
    }

    /// Ends the write: folds the write-ahead log into the file.
    pub fn finish(self) {
        self.store.checkpoint();
    }

    /// Gives up a write that failed: a gallery this writer created is removed again.
    pub fn discard(self) {
        let (path, created) = (self.store.path.clone(), self.created);
        drop(self.store);
        if created {
            remove_files(&path);
        }
    }
}

/// `--fill-rgb` as stored: `R,G,B`, or `none`.
fn fill_text(fill: Option<[u8; 3]>) -> String {
    fill.map_or("none".into(), |[r, g, b]| format!("{r},{g},{b}"))
}

/// Records an epoch's skip rule, or refuses one that differs from the rule it was built
/// with (an epoch without a recorded rule takes this one).
fn record_skip_rule(
    tx: &rusqlite::Transaction,
    db: &Path,
    epoch_id: i64,
    label: &str,
    rule: SkipRule,
) -> Result<()> {
    let (nodata, fill): (Option<f64>, Option<String>) = tx.query_row(
        "SELECT max_nodata, fill_rgb FROM epochs WHERE id = ?1",
        [epoch_id],
        |r| Ok((r.get(0)?, r.get(1)?)),
    )?;
    let want_fill = fill_text(rule.fill_rgb);
    let clash = |flag: &str, have: String, want: String| {
        Err(Error::gallery(
            db,
            format!("epoch {label} was built with --{flag} {have}; this build asks for {want} (use the same value, or another epoch label)"),
        ))
    };
    match (nodata, fill) {
        (Some(n), _) if n != rule.max_nodata => {
            clash("max-nodata", n.to_string(), rule.max_nodata.to_string())
        }
        (_, Some(f)) if f != want_fill => clash("fill-rgb", f, want_fill),
        (Some(_), Some(_)) => Ok(()),
        _ => {
            tx.execute(
                "UPDATE epochs SET max_nodata = ?1, fill_rgb = ?2 WHERE id = ?3",
                params![rule.max_nodata, want_fill, epoch_id],
            )?;
            Ok(())
        }
    }
}

impl Store {
    /// Columns of the cells of one grid row of an epoch and scale already handled (a tile
    /// or a skipped cell): the build looks a row up just before cutting it.
    pub fn done_cols(&self, epoch_id: i64, scale: f64, row: i64) -> Result<HashSet<i64>> {
        let mut st = self.conn.prepare_cached(
            "SELECT col FROM tiles WHERE epoch_id = ?1 AND scale = ?2 AND row = ?3
             UNION ALL SELECT col FROM skipped WHERE epoch_id = ?1 AND scale = ?2 AND row = ?3",
        )?;
        let cols = st
            .query_map(params![epoch_id, scale, row], |r| r.get(0))?
            .collect::<rusqlite::Result<_>>()?;
        Ok(cols)
    }
}

/// Records parameters (new gallery), epochs and mosaics in one transaction.
fn register(
    store: &mut Store,
    params: &GalleryParams,
    source: Option<&str>,
    stamp: Option<&ShardStamp>,
    epochs: &[NewEpoch],
) -> Result<Registered> {
    let path = store.path.clone();
    // Immediate: it reads before it writes, and a concurrent build's commit in between
    // would otherwise fail the upgrade to a write at once (SQLITE_BUSY) instead of waiting.
    let tx = store
        .conn
        .transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
    let has: i64 = tx.query_row("SELECT count(*) FROM gallery", [], |r| r.get(0))?;
    if has == 0 {
        set_params(&tx, params, source)?;
        if let Some(s) = stamp {
            write_stamp(&tx, s)?;
        }
    } else {
        check_source(&tx, &path, source)?;
        check_stamp(&tx, &path, stamp)?;
    }
    let mut epoch_ids = Vec::with_capacity(epochs.len());
    let mut mosaic_ids = Vec::with_capacity(epochs.len());
    for e in epochs {
        tx.execute(
            "INSERT OR IGNORE INTO epochs(label) VALUES (?1)",
            [&e.label],
        )?;
        let eid: i64 = tx.query_row("SELECT id FROM epochs WHERE label = ?1", [&e.label], |r| {
            r.get(0)
        })?;
        if let Some(rule) = e.skip_rule {
            record_skip_rule(&tx, &path, eid, &e.label, rule)?;
        }
        if let Some(m) = e.map_accuracy_m {
            tx.execute(
                "UPDATE epochs SET map_accuracy_m = ?1 WHERE id = ?2",
                params![m, eid],
            )?;
        }
        let mut ids = Vec::with_capacity(e.mosaics.len());
        for m in &e.mosaics {
            let b = &m.bbox;
            tx.execute(
                "INSERT OR IGNORE INTO mosaics(epoch_id, path, srs, width, height, min_lat, min_lon, max_lat, max_lon)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                params![
                    eid, m.path, m.srs, m.width as i64, m.height as i64,
                    b.min_lat, b.min_lon, b.max_lat, b.max_lon
                ],
            )?;
            ids.push(tx.query_row(
                "SELECT id FROM mosaics WHERE epoch_id = ?1 AND path = ?2",
                params![eid, m.path],
                |r| r.get(0),
            )?);
        }
        epoch_ids.push(eid);
        mosaic_ids.push(ids);
    }
    tx.commit()?;
    Ok(Registered {
        epoch_ids,
        mosaic_ids,
    })
}
