//! A part of a gallery copied into a new one: the chosen tiles (every epoch and scale they
//! have), their epochs (with their skip rules and map accuracies), mosaics, footprints,
//! embeddings and patch descriptors (with the transforms of adapted models), the refinement
//! features their windows reach, with the source's parameters, models and tile ids, so
//! queries inside the part give the source gallery's answers.

use std::path::Path;

use rusqlite::params;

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
