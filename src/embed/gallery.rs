//! `skyfix embed`: fill in the embeddings a gallery is missing for a model.
//!
//! Resumable and batched: tiles without a vector for the model are read in id order, a reader
//! thread decodes and pre-processes the next batch (in parallel) while the model runs on the
//! current one, and each batch is committed in one transaction. A killed run loses at most
//! the batch in flight.

use std::path::Path;
use std::time::Instant;

use rayon::prelude::*;
use rusqlite::{params, OpenFlags};
use serde::Serialize;

use super::{to_blob, Embedder, Manifest};
use crate::error::{Error, Result};
use crate::store::Store;

/// What `skyfix embed --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct EmbedReport {
    pub db: String,
    pub model: String,
    pub dim: usize,
    /// Tiles embedded by this run.
    pub embedded: u64,
    /// Tiles that already had a vector for this model.
    pub existing: u64,
    pub seconds: f64,
    /// Seconds spent loading the model (hashing the file, creating the session).
    pub load_seconds: f64,
    /// Seconds spent inside the ONNX Runtime session.
    pub inference_seconds: f64,
    pub tiles_per_s: f64,
}

/// Records `m` in the gallery (or checks it against the stored model of the same id).
fn register_model(store: &Store, e: &Embedder) -> Result<()> {
    let m = &e.manifest;
    if let Some(old) = store.models()?.into_iter().find(|x| x.id == m.id) {
        if old.dim != m.dim || old.file_sha256 != e.file_sha256 {
            return Err(Error::gallery(
                &store.path,
                format!(
                    "holds embeddings of model '{}' (dim {}, sha256 {}), but {} is dim {} sha256 {}: give the new model another id",
                    m.id, old.dim, &old.file_sha256[..12], m.model.display(), m.dim, &e.file_sha256[..12]
                ),
            ));
        }
        return Ok(());
    }
    store.conn.execute(
        "INSERT INTO models (id, dim, file_sha256, manifest) VALUES (?1, ?2, ?3, ?4)",
        params![m.id, m.dim as i64, e.file_sha256, m.to_toml()],
    )?;
    Ok(())
}

/// Embeds every tile of the gallery at `db` that has no vector for `manifest`'s model.
pub fn embed_gallery(
    db: &Path,
    manifest: Manifest,
    batch: usize,
    progress: &indicatif::ProgressBar,
) -> Result<EmbedReport> {
    let t0 = Instant::now();
    if batch == 0 {
        return Err(Error::invalid("batch", 0, "must be > 0"));
    }
    if !Store::check(db)? {
        return Err(Error::NotSkyfixDb {
            path: db.to_path_buf(),
            why: "no such gallery (build one with skyfix build)".into(),
        });
    }
    // Load the model before touching the gallery: a bad model leaves it as it was.
    let mut embedder = Embedder::new(manifest, 0)?;
    let load_seconds = t0.elapsed().as_secs_f64();
    let mut store = Store::open_write(db)?;
    let total: i64 = store
        .conn
        .query_row("SELECT count(*) FROM tiles", [], |r| r.get(0))?;
    if total == 0 {
        return Err(Error::gallery(db, "has no tiles to embed"));
    }
    let model_id = embedder.manifest.id.clone();
    let existing: i64 = store.conn.query_row(
        "SELECT count(*) FROM embeddings WHERE model_id = ?1",
        [&model_id],
        |r| r.get(0),
    )?;
    let todo: Vec<i64> = {
        let mut st = store.conn.prepare(
            "SELECT t.id FROM tiles t WHERE NOT EXISTS
               (SELECT 1 FROM embeddings e WHERE e.model_id = ?1 AND e.tile_id = t.id)
             ORDER BY t.id",
        )?;
        let ids = st
            .query_map([&model_id], |r| r.get(0))?
            .collect::<rusqlite::Result<_>>()?;
        ids
    };
    register_model(&store, &embedder)?;
    store.conn.execute(
        "INSERT OR REPLACE INTO gallery(key, value) VALUES ('default_model', ?1)",
        [&model_id],
    )?;
    progress.set_length(todo.len() as u64);

    // Reader: decode + pre-process the next batch while the model runs.
    let size = embedder.manifest.input_size as usize;
    let per = 3 * size * size;
    let manifest = embedder.manifest.clone();
    let db_path = db.to_path_buf();
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<(Vec<i64>, Vec<f32>)>>(1);
    let reader = std::thread::spawn(move || {
        let conn =
            match rusqlite::Connection::open_with_flags(&db_path, OpenFlags::SQLITE_OPEN_READ_ONLY)
            {
                Ok(c) => c,
                Err(e) => {
                    let _ = tx.send(Err(e.into()));
                    return;
                }
            };
        for ids in todo.chunks(batch) {
            let r = (|| -> Result<(Vec<i64>, Vec<f32>)> {
                let mut st = conn.prepare_cached("SELECT image FROM tiles WHERE id = ?1")?;
                let blobs: Vec<Vec<u8>> = ids
                    .iter()
                    .map(|id| st.query_row([id], |r| r.get(0)))
                    .collect::<rusqlite::Result<_>>()?;
                let mut pixels = vec![0f32; per * ids.len()];
                pixels
                    .par_chunks_mut(per)
                    .zip(blobs.par_iter().zip(ids.par_iter()))
                    .try_for_each(|(out, (blob, id))| -> Result<()> {
                        let img = image::load_from_memory(blob)
                            .map_err(|e| {
                                Error::gallery(&db_path, format!("tile {id} image is corrupt: {e}"))
                            })?
                            .to_rgb8();
                        super::preprocess_into(&manifest, &img, out);
                        Ok(())
                    })?;
                Ok((ids.to_vec(), pixels))
            })();
            let failed = r.is_err();
            if tx.send(r).is_err() || failed {
                return;
            }
        }
    });

    let mut embedded = 0u64;
    let mut inference = 0.0;
    let mut result = Ok(());
    for msg in rx {
        let (ids, pixels) = match msg {
            Ok(v) => v,
            Err(e) => {
                result = Err(e);
                break;
            }
        };
        let ti = Instant::now();
        let vecs = match embedder.run(pixels, ids.len()) {
            Ok(v) => v,
            Err(e) => {
                result = Err(e);
                break;
            }
        };
        inference += ti.elapsed().as_secs_f64();
        let tx = store.conn.transaction()?;
        {
            let mut ins = tx.prepare_cached(
                "INSERT OR IGNORE INTO embeddings (tile_id, model_id, vector) VALUES (?1, ?2, ?3)",
            )?;
            for (id, v) in ids.iter().zip(&vecs) {
                ins.execute(params![id, model_id, to_blob(v)])?;
            }
            tx.execute(
                "UPDATE models SET generation = generation + 1 WHERE id = ?1",
                [&model_id],
            )?;
        }
        tx.commit()?;
        embedded += ids.len() as u64;
        progress.inc(ids.len() as u64);
    }
    let _ = reader.join();
    result?;
    progress.finish_and_clear();
    let seconds = t0.elapsed().as_secs_f64();
    Ok(EmbedReport {
        db: db.display().to_string(),
        model: model_id,
        dim: embedder.manifest.dim,
        embedded,
        existing: existing as u64,
        seconds,
        load_seconds,
        inference_seconds: inference,
        tiles_per_s: if seconds > 0.0 {
            embedded as f64 / seconds
        } else {
            0.0
        },
    })
}
