//! `skyfix embed`: fill in the embeddings a gallery is missing for a model.
//!
//! Resumable and batched: tiles without a vector for the model are read in id order, a reader
//! thread decodes and pre-processes the next batch (in parallel) while the model runs on the
//! current one, and each batch is committed in one transaction (the model is registered with
//! the first one). A killed run loses at most the batch in flight; an interrupted one stops
//! after the batch it is committing.

use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::{Embedder, Manifest};
use crate::error::{Error, Result};
use crate::interrupt;
use crate::progress::Progress;
use crate::store::embeddings::{NewModel, StoredTransform, VectorRow};
use crate::store::Store;

/// Most tiles per inference batch (`--batch`).
pub const MAX_BATCH: usize = 256;

/// Tiles per inference batch of `skyfix embed` unless `--batch` says otherwise, and of the
/// embedding `build --model` and `import --model` run after their tiles. On the 2-core
/// AVX-512/AMX machine the int8 model embeds 7-17% more tiles a second in batches of 8
/// than of 16 (probably because a smaller batch's activations stay in the cores' 2 MB
/// caches), f32 the same within noise and bit for bit; batches of 2 or 4 are slower again
/// (`cargo bench --bench embed`, README "int8 model").
pub const DEFAULT_BATCH: usize = 8;

/// Most bytes of pre-processed pixels one batch holds (larger batches are split).
const PIXEL_BUDGET_BYTES: usize = 256 << 20;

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

/// Gives `e` the fitted transform its manifest names, from the gallery.
pub fn load_transform(store: &Store, e: &mut Embedder) -> Result<()> {
    fitted_transform(store, e).map(|_| ())
}

/// For a model that applies a fitted transform (`skyfix adapt`): the transform as the
/// gallery stores it, given to the embedder.
fn fitted_transform(store: &Store, e: &mut Embedder) -> Result<Option<StoredTransform>> {
    let Some(sha) = e.manifest.transform.clone() else {
        return Ok(None);
    };
    let stored = store
        .transform(&e.manifest.id)?
        .filter(|t| t.sha256 == sha)
        .ok_or_else(|| {
            Error::gallery(
                &store.path,
                format!(
                    "holds no transform {} for model {} (run skyfix adapt)",
                    &sha[..12.min(sha.len())],
                    e.manifest.id
                ),
            )
        })?;
    let fitted = super::Fitted::decode(&stored.data).ok_or_else(|| {
        Error::corrupt(
            &store.path,
            format!("transform of model {} is corrupt", e.manifest.id),
        )
    })?;
    e.set_fitted(fitted)?;
    Ok(Some(stored))
}

/// A batch of pre-processed tiles: their ids and NCHW pixels.
type Batch = (Vec<i64>, Vec<f32>);

/// Reads, decodes and pre-processes the tiles `todo` in batches, sending each on `tx`.
fn read_batches(
    db: PathBuf,
    todo: Vec<i64>,
    batch: usize,
    m: Manifest,
    tx: SyncSender<Result<Batch>>,
) {
    let store = match Store::open_read(&db) {
        Ok(s) => s,
        Err(e) => {
            let _ = tx.send(Err(e));
            return;
        }
    };
    let size = m.input_size as usize;
    let per = 3 * size * size;
    for ids in todo.chunks(batch) {
        let r = (|| -> Result<Batch> {
            let blobs: Vec<Vec<u8>> = ids
                .iter()
                .map(|&id| store.tile_image(id).map(|(b, _)| b))
                .collect::<Result<_>>()?;
            let mut pixels = vec![0f32; per * ids.len()];
            pixels
                .par_chunks_mut(per)
                .zip(blobs.par_iter().zip(ids.par_iter()))
                .try_for_each(|(out, (blob, id))| -> Result<()> {
                    let img = crate::imagery::decode(blob)
                        .map_err(|e| {
                            Error::corrupt(&db, format!("tile {id} image is corrupt: {e}"))
                        })?
                        .to_rgb8();
                    super::preprocess_into(&m, &img, out);
                    Ok(())
                })?;
            Ok((ids.to_vec(), pixels))
        })();
        let failed = r.is_err();
        if tx.send(r).is_err() || failed {
            return;
        }
    }
}

/// Runs the model on every batch from `rx` and commits the vectors; returns how many tiles
/// were embedded and the seconds spent in inference.
fn embed_batches(
    store: &mut Store,
    embedder: &mut Embedder,
    model: &NewModel,
    rx: Receiver<Result<Batch>>,
    progress: &dyn Progress,
) -> (u64, f64, Result<()>) {
    let (mut embedded, mut inference) = (0u64, 0.0);
    for msg in rx {
        let step = (|| -> Result<usize> {
            let (ids, pixels) = msg?;
            let ti = Instant::now();
            let vecs = embedder.run_full(pixels, ids.len())?;
            inference += ti.elapsed().as_secs_f64();
            let rows: Vec<VectorRow> = ids
                .into_iter()
                .zip(vecs)
                .map(|(tile_id, e)| VectorRow {
                    tile_id,
                    vector: e.global,
                    patches: e.patches,
                })
                .collect();
            store.write_embeddings(model, &rows)
        })();
        match step {
            Ok(n) => {
                embedded += n as u64;
                progress.advance(n as u64);
            }
            Err(e) => return (embedded, inference, Err(e)),
        }
        if let Err(e) = interrupt::check() {
            return (embedded, inference, Err(e));
        }
    }
    (embedded, inference, Ok(()))
}

/// Embeds every tile of the gallery at `db` that has no vector for `manifest`'s model.
pub fn embed_gallery(
    db: &Path,
    manifest: Manifest,
    batch: usize,
    progress: &dyn Progress,
) -> Result<EmbedReport> {
    embed_fitted(db, manifest, None, batch, progress)
}

/// [`embed_gallery`] for a model whose fitted transform is not in the gallery yet
/// (`skyfix adapt`): it is stored with the first committed batch. With `fresh` None, the
/// manifest's transform (if it names one) must already be in the gallery.
pub fn embed_fitted(
    db: &Path,
    manifest: Manifest,
    fresh: Option<(super::Fitted, StoredTransform)>,
    batch: usize,
    progress: &dyn Progress,
) -> Result<EmbedReport> {
    let t0 = Instant::now();
    crate::value::count("batch", batch, 1, MAX_BATCH)?;
    if !Store::check(db)? {
        return Err(Error::NotSkyfixDb {
            path: db.to_path_buf(),
            why: "no such gallery (build one with skyfix build)".into(),
            kind: crate::error::ErrorKind::NotFound,
        });
    }
    // Load the model before touching the gallery: a bad model leaves it as it was.
    let embedder = Embedder::new(manifest, 0)?;
    embed_loaded(db, embedder, fresh, t0, batch, progress)
}

/// [`embed_gallery`] with a model already loaded (at `t0`).
pub fn embed_with(
    db: &Path,
    embedder: Embedder,
    t0: Instant,
    batch: usize,
    progress: &dyn Progress,
) -> Result<EmbedReport> {
    embed_loaded(db, embedder, None, t0, batch, progress)
}

fn embed_loaded(
    db: &Path,
    mut embedder: Embedder,
    fresh: Option<(super::Fitted, StoredTransform)>,
    t0: Instant,
    batch: usize,
    progress: &dyn Progress,
) -> Result<EmbedReport> {
    let load_seconds = t0.elapsed().as_secs_f64();
    crate::value::count("batch", batch, 1, MAX_BATCH)?;
    // The transform first: the forward pass below pools with it.
    let transform = match fresh {
        Some((fitted, stored)) => {
            embedder.set_fitted(fitted)?;
            Some(stored)
        }
        None => fitted_transform(&Store::open_read(db)?, &mut embedder)?,
    };
    // Identity and one real forward pass, read-only: a failed embed changes nothing.
    let todo = super::identity::check_gallery(db, &mut embedder)?;
    let mut store = Store::open_write(db)?;
    let m = &embedder.manifest;
    let model = NewModel {
        id: m.id.clone(),
        dim: m.dim,
        file_sha256: embedder.file_sha256.clone(),
        manifest: m.to_toml(),
        transform,
    };
    let existing = store.embedding_count(&model.id)?;
    if todo.is_empty() {
        // Nothing to add, but the model asked for becomes the default.
        store.write_embeddings(&model, &[])?;
    }
    progress.phase("embed", todo.len() as u64);
    // A batch's pixels stay within the budget whatever the input size.
    let per_image = 12 * (m.input_size as usize).pow(2);
    let batch = batch.min((PIXEL_BUDGET_BYTES / per_image).max(1));
    let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Batch>>(1);
    let (path, reader_manifest) = (db.to_path_buf(), embedder.manifest.clone());
    let reader = std::thread::spawn(move || read_batches(path, todo, batch, reader_manifest, tx));
    let (embedded, inference, result) =
        embed_batches(&mut store, &mut embedder, &model, rx, progress);
    let _ = reader.join();
    result?;
    progress.finish();
    let seconds = t0.elapsed().as_secs_f64();
    Ok(EmbedReport {
        db: db.display().to_string(),
        model: model.id,
        dim: model.dim,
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
