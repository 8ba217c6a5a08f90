//! A part of a gallery copied into a new one: the chosen tiles (every epoch and scale they
//! have), their epochs (with their skip rules and map accuracies), mosaics, footprints,
//! embeddings and patch descriptors (with the transforms of adapted models), the refinement
//! features their windows reach, with the source's parameters, models and tile ids, so
//! queries inside the part give the source gallery's answers.

use std::path::Path;

use rusqlite::{params, OptionalExtension};

use super::Store;
use crate::error::Result;

/// Tiles and embeddings copied.
#[derive(Debug, Clone, Copy)]
pub struct Copied {
    pub tiles: u64,
    pub embeddings: u64,
    /// Blocks of refinement features.
    pub feature_blocks: u64,
}

/// Every column of each copied table, so the copy does not depend on column order.
const COPY_SQL: &str = "
    INSERT INTO main.gallery (key, value) SELECT key, value FROM src.gallery;
    INSERT INTO main.epochs (id, label, created_at, max_nodata, fill_rgb, map_accuracy_m)
      SELECT id, label, created_at, max_nodata, fill_rgb, map_accuracy_m FROM src.epochs
      WHERE id IN (SELECT epoch_id FROM src.tiles WHERE id IN (SELECT id FROM temp.keep));
    INSERT INTO main.mosaics (id, epoch_id, path, srs, width, height, min_lat, min_lon, max_lat, max_lon)
      SELECT id, epoch_id, path, srs, width, height, min_lat, min_lon, max_lat, max_lon FROM src.mosaics
      WHERE id IN (SELECT mosaic_id FROM src.tiles WHERE id IN (SELECT id FROM temp.keep));
    INSERT INTO main.tiles (id, epoch_id, scale, row, col, lat, lon, width_m, z, x, y, mosaic_id,
                            px, format, nodata, image, class)
      SELECT id, epoch_id, scale, row, col, lat, lon, width_m, z, x, y, mosaic_id,
             px, format, nodata, image, class FROM src.tiles
      WHERE id IN (SELECT id FROM temp.keep);
    INSERT INTO main.tiles_rtree (id, min_lon, max_lon, min_lat, max_lat)
      SELECT id, min_lon, max_lon, min_lat, max_lat FROM src.tiles_rtree
      WHERE id IN (SELECT id FROM temp.keep);
    INSERT INTO main.models (id, dim, file_sha256, manifest, generation, created_at)
      SELECT id, dim, file_sha256, manifest, generation, created_at FROM src.models;
    INSERT INTO main.embeddings (tile_id, model_id, vector)
      SELECT tile_id, model_id, vector FROM src.embeddings
      WHERE tile_id IN (SELECT id FROM temp.keep);
    INSERT INTO main.transforms (model_id, sha256, data, fitted_on)
      SELECT model_id, sha256, data, fitted_on FROM src.transforms;
    INSERT INTO main.patches (tile_id, model_id, grid, dim, data)
      SELECT tile_id, model_id, grid, dim, data FROM src.patches
      WHERE tile_id IN (SELECT id FROM temp.keep);
    DROP TABLE temp.keep;";

/// Copies the tiles `keep` of `src` (and everything they need) into a new gallery at `dst`,
/// left as one self-contained file.
pub fn copy_tiles(src: &Store, keep: &[i64], dst: &Path) -> Result<Copied> {
    let mut out = Store::open_write(dst)?;
    let src_path = std::path::absolute(&src.path)?.display().to_string();
    out.conn
        .execute("ATTACH DATABASE ?1 AS src", params![src_path])?;
    let tx = out.conn.transaction()?;
    tx.execute_batch("CREATE TEMP TABLE keep (id INTEGER PRIMARY KEY)")?;
    {
        let mut ins = tx.prepare("INSERT INTO temp.keep (id) VALUES (?1)")?;
        for id in keep {
            ins.execute([id])?;
        }
    }
    tx.execute_batch(COPY_SQL)?;
    let feature_blocks = super::features::copy_features(&tx)?;
    let embeddings: i64 = tx.query_row("SELECT count(*) FROM main.embeddings", [], |r| r.get(0))?;
    tx.commit()?;
    out.conn.execute_batch("DETACH DATABASE src")?;
    out.compact()?;
    Ok(Copied {
        tiles: keep.len() as u64,
        embeddings: embeddings as u64,
        feature_blocks,
    })
}

/// The tiles of `temp.keep` (id, new_id) added from `src` to a gallery already holding
/// others: epochs matched by label and mosaics by (epoch, path), added where missing; tiles,
/// their index rows, embeddings and patch descriptors under their new ids.
const MERGE_SQL: &str = "
    INSERT INTO main.epochs (label, created_at, max_nodata, fill_rgb, map_accuracy_m)
      SELECT label, created_at, max_nodata, fill_rgb, map_accuracy_m FROM src.epochs
      WHERE id IN (SELECT epoch_id FROM src.tiles WHERE id IN (SELECT id FROM temp.keep))
        AND label NOT IN (SELECT label FROM main.epochs);
    CREATE TEMP TABLE emap AS
      SELECT s.id AS old, m.id AS new FROM src.epochs s JOIN main.epochs m ON m.label = s.label;
    INSERT INTO main.mosaics (epoch_id, path, srs, width, height, min_lat, min_lon, max_lat, max_lon)
      SELECT e.new, s.path, s.srs, s.width, s.height, s.min_lat, s.min_lon, s.max_lat, s.max_lon
      FROM src.mosaics s JOIN temp.emap e ON e.old = s.epoch_id
      WHERE s.id IN (SELECT mosaic_id FROM src.tiles WHERE id IN (SELECT id FROM temp.keep))
        AND NOT EXISTS (SELECT 1 FROM main.mosaics m WHERE m.epoch_id = e.new AND m.path = s.path);
    CREATE TEMP TABLE mmap AS
      SELECT s.id AS old, m.id AS new FROM src.mosaics s JOIN temp.emap e ON e.old = s.epoch_id
      JOIN main.mosaics m ON m.epoch_id = e.new AND m.path = s.path;
    INSERT INTO main.tiles (id, epoch_id, scale, row, col, lat, lon, width_m, z, x, y, mosaic_id,
                            px, format, nodata, image, class)
      SELECT k.new_id, e.new, t.scale, t.row, t.col, t.lat, t.lon, t.width_m, t.z, t.x, t.y,
             mm.new, t.px, t.format, t.nodata, t.image, t.class
      FROM src.tiles t JOIN temp.keep k ON k.id = t.id JOIN temp.emap e ON e.old = t.epoch_id
      LEFT JOIN temp.mmap mm ON mm.old = t.mosaic_id;
    INSERT INTO main.tiles_rtree (id, min_lon, max_lon, min_lat, max_lat)
      SELECT k.new_id, r.min_lon, r.max_lon, r.min_lat, r.max_lat
      FROM src.tiles_rtree r JOIN temp.keep k ON k.id = r.id;
    INSERT INTO main.embeddings (tile_id, model_id, vector)
      SELECT k.new_id, s.model_id, s.vector FROM src.embeddings s JOIN temp.keep k ON k.id = s.tile_id;
    INSERT INTO main.patches (tile_id, model_id, grid, dim, data)
      SELECT k.new_id, s.model_id, s.grid, s.dim, s.data FROM src.patches s
      JOIN temp.keep k ON k.id = s.tile_id;
    DROP TABLE temp.emap;
    DROP TABLE temp.mmap;
    DROP TABLE temp.keep;";

/// A model or adapted transform that `src` and the gallery being merged into do not hold
/// alike (their vectors would not be comparable, or some tiles would lack them).
const MODELS_DIFFER_SQL: &str = "
    SELECT s.id FROM src.models s LEFT JOIN main.models m ON m.id = s.id
      WHERE m.id IS NULL OR m.dim != s.dim OR m.file_sha256 IS NOT s.file_sha256
    UNION
    SELECT m.id FROM main.models m LEFT JOIN src.models s ON s.id = m.id WHERE s.id IS NULL
    UNION
    SELECT s.model_id FROM src.transforms s LEFT JOIN main.transforms m ON m.model_id = s.model_id
      WHERE m.sha256 IS NOT s.sha256
    UNION
    SELECT m.model_id FROM main.transforms m LEFT JOIN src.transforms s ON s.model_id = m.model_id
      WHERE s.sha256 IS NULL
    LIMIT 1";

/// Adds the tiles `keep` of `src` (with their epochs, mosaics, embeddings and patch
/// descriptors) to the gallery at `dst`, made by [`copy_tiles`] from another gallery of the
/// same grid and models; the tiles get ids after `dst`'s. Cells `dst` already holds are
/// the caller's to leave out. Refinement features are not merged (`skyfix features`
/// makes them on the result).
pub fn merge_tiles(dst: &Path, src: &Store, keep: &[i64]) -> Result<Copied> {
    let mut out = Store::open_write(dst)?;
    let src_path = std::path::absolute(&src.path)?.display().to_string();
    out.conn
        .execute("ATTACH DATABASE ?1 AS src", params![src_path])?;
    let tx = out.conn.transaction()?;
    let differ: Option<String> = tx
        .query_row(MODELS_DIFFER_SQL, [], |r| r.get(0))
        .optional()?;
    if let Some(model) = differ {
        return Err(crate::error::Error::gallery(
            &src.path,
            format!("holds model {model} otherwise than the galleries merged before it (adapted on its own: adapt the gallery exported for a flight, not each shard)"),
        ));
    }
    let next: i64 = tx.query_row("SELECT coalesce(max(id), 0) + 1 FROM main.tiles", [], |r| {
        r.get(0)
    })?;
    tx.execute_batch("CREATE TEMP TABLE keep (id INTEGER PRIMARY KEY, new_id INTEGER NOT NULL)")?;
    {
        let mut ins = tx.prepare("INSERT INTO temp.keep (id, new_id) VALUES (?1, ?2)")?;
        for (i, id) in keep.iter().enumerate() {
            ins.execute([*id, next + i as i64])?;
        }
    }
    tx.execute_batch(MERGE_SQL)?;
    let embeddings: i64 = tx.query_row("SELECT count(*) FROM main.embeddings", [], |r| r.get(0))?;
    tx.commit()?;
    out.conn.execute_batch("DETACH DATABASE src")?;
    Ok(Copied {
        tiles: keep.len() as u64,
        embeddings: embeddings as u64,
        feature_blocks: 0,
    })
}

impl Store {
    /// Finishes a gallery assembled from shards: drops their stamp (it is none of them)
    /// and, when `merged` from several, the refinement features (each shard's cover only
    /// its part), then compacts it.
    pub fn finish_assembly(&mut self, merged: bool) -> Result<()> {
        let tx = self.conn.transaction()?;
        if merged {
            tx.execute_batch("DELETE FROM feature_blocks; DELETE FROM feature_grids;")?;
        }
        super::shard::clear_stamp(&tx)?;
        tx.commit()?;
        self.compact()
    }
}
