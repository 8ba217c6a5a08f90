//! The onboard flight gallery: a skyfix database holding only the tiles whose centres lie in
//! the area (every epoch and scale) and their embeddings, with the tile ids, parameters and
//! models of the region gallery, so `locate`/`track` give the same answers inside it.

use std::path::Path;

use rusqlite::params;

use super::area::Area;
use crate::error::{Error, Result};
use crate::store::Store;

/// Tiles and embeddings copied.
#[derive(Debug, Clone, Copy)]
pub struct Copied {
    pub tiles: u64,
    pub embeddings: u64,
}

/// Copies the part of `src` inside `area` into a new gallery at `tmp`.
pub fn copy(src: &Store, area: &Area, tmp: &Path) -> Result<Copied> {
    let mut keep: Vec<i64> = Vec::new();
    {
        let mut st = src
            .conn
            .prepare("SELECT id, lat, lon FROM tiles ORDER BY id")?;
        let mut rows = st.query([])?;
        while let Some(r) = rows.next()? {
            if area.contains(r.get(1)?, r.get(2)?) {
                keep.push(r.get(0)?);
            }
        }
    }
    if keep.is_empty() {
        return Err(Error::NotFound(format!(
            "no tile of {} has its centre inside the area",
            src.path.display()
        )));
    }
    let mut out = Store::open_write(tmp)?;
    let src_path = std::path::absolute(&src.path)?.display().to_string();
    out.conn
        .execute("ATTACH DATABASE ?1 AS src", params![src_path])?;
    let tx = out.conn.transaction()?;
    tx.execute_batch("CREATE TEMP TABLE keep (id INTEGER PRIMARY KEY)")?;
    {
        let mut ins = tx.prepare("INSERT INTO temp.keep (id) VALUES (?1)")?;
        for id in &keep {
            ins.execute([id])?;
        }
    }
    tx.execute_batch(
        "INSERT INTO main.gallery SELECT * FROM src.gallery;
         INSERT INTO main.epochs SELECT * FROM src.epochs
           WHERE id IN (SELECT epoch_id FROM src.tiles WHERE id IN (SELECT id FROM temp.keep));
         INSERT INTO main.mosaics SELECT * FROM src.mosaics
           WHERE id IN (SELECT mosaic_id FROM src.tiles WHERE id IN (SELECT id FROM temp.keep));
         INSERT INTO main.tiles SELECT * FROM src.tiles WHERE id IN (SELECT id FROM temp.keep);
         INSERT INTO main.tiles_rtree SELECT * FROM src.tiles_rtree
           WHERE id IN (SELECT id FROM temp.keep);
         INSERT INTO main.models SELECT * FROM src.models;
         INSERT INTO main.embeddings SELECT * FROM src.embeddings
           WHERE tile_id IN (SELECT id FROM temp.keep);
         DROP TABLE temp.keep;",
    )?;
    let embeddings: i64 = tx.query_row("SELECT count(*) FROM main.embeddings", [], |r| r.get(0))?;
    tx.commit()?;
    out.conn.execute_batch("DETACH DATABASE src")?;
    // One self-contained file for the companion computer.
    out.conn.pragma_update(None, "journal_mode", "DELETE")?;
    out.conn.execute_batch("VACUUM")?;
    Ok(Copied {
        tiles: keep.len() as u64,
        embeddings: embeddings as u64,
    })
}
