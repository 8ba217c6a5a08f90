//! Models and their embeddings: the blob codec, the writes `embed` makes, and the vector
//! loader the index is built from.
//!
//! A vector is stored as the little-endian bytes of its `dim` f32 components. A model is
//! registered in the same transaction as its first embeddings, so a failed `embed` leaves no
//! trace of it.

use rusqlite::{params, OptionalExtension};
use serde::Serialize;

use super::params::set_default_model;
use super::Store;
use crate::error::{Error, Result};

/// Largest embedding dimension a gallery may record.
pub const MAX_DIM: usize = 65536;

/// A model whose embeddings the gallery holds.
#[derive(Debug, Clone, Serialize)]
pub struct ModelRow {
    pub id: String,
    pub dim: usize,
    pub file_sha256: String,
    /// The manifest as TOML, with an absolute model path.
    #[serde(skip)]
    pub manifest: String,
    pub generation: i64,
    /// Tiles embedded with this model.
    pub embedded: i64,
    /// What an adapted model was fitted on (epochs, tiles, pairs, augmentation); null for
    /// a model without a fitted transform.
    pub fitted_on: Option<serde_json::Value>,
    /// sha256 of an adapted model's fitted transform; null for a model without one.
    pub transform_sha256: Option<String>,
}

/// A model about to be written with its first embeddings.
#[derive(Debug, Clone)]
pub struct NewModel {
    pub id: String,
    pub dim: usize,
    pub file_sha256: String,
    pub manifest: String,
    /// The transform an adapted model fitted on the gallery.
    pub transform: Option<StoredTransform>,
}

/// A fitted transform as stored: its encoded bytes, their sha256, and a JSON note of what
/// it was fitted on.
#[derive(Debug, Clone)]
pub struct StoredTransform {
    pub sha256: String,
    pub data: Vec<u8>,
    pub fitted_on: String,
}

/// Patch descriptors of one tile: `grid x grid` patches of `dim` int8 values.
#[derive(Debug, Clone, PartialEq)]
pub struct Patches {
    pub grid: usize,
    pub dim: usize,
    pub data: Vec<i8>,
}

/// One tile's vectors to write.
#[derive(Debug, Clone)]
pub struct VectorRow {
    pub tile_id: i64,
    pub vector: Vec<f32>,
    pub patches: Option<Patches>,
}

/// Largest patch grid side and descriptor dim read back.
const MAX_GRID: usize = 64;
const MAX_PATCH_DIM: usize = 1024;

fn i8_blob(v: &[i8]) -> Vec<u8> {
    v.iter().map(|x| *x as u8).collect()
}

/// One stored vector with the metadata of its tile.
pub struct StoredVector<'a> {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub epoch: &'a str,
    pub scale: f64,
    /// `dim` f32 values, little-endian.
    pub blob: &'a [u8],
}

/// Little-endian f32 bytes of a vector, as stored in the gallery.
pub fn to_blob(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A stored vector back from its bytes.
pub fn from_blob(b: &[u8]) -> Vec<f32> {
    let mut v = Vec::with_capacity(b.len() / 4);
    decode_into(b, &mut v);
    v
}

/// Appends the f32 values of a stored vector to `out`.
pub fn decode_into(b: &[u8], out: &mut Vec<f32>) {
    out.extend(
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
    );
}

impl Store {
    /// Every model with embeddings in the gallery.
    pub fn models(&self) -> Result<Vec<ModelRow>> {
        let mut st = self.conn.prepare(
            "SELECT m.id, m.dim, m.file_sha256, m.manifest, m.generation,
                    (SELECT count(*) FROM embeddings e WHERE e.model_id = m.id),
                    (SELECT t.fitted_on FROM transforms t WHERE t.model_id = m.id),
                    (SELECT t.sha256 FROM transforms t WHERE t.model_id = m.id)
             FROM models m ORDER BY m.created_at, m.id",
        )?;
        let rows: Vec<ModelRow> = st
            .query_map([], |r| {
                Ok(ModelRow {
                    id: r.get(0)?,
                    dim: r.get::<_, i64>(1)?.clamp(0, i64::MAX) as usize,
                    file_sha256: r.get(2)?,
                    manifest: r.get(3)?,
                    generation: r.get(4)?,
                    embedded: r.get(5)?,
                    // A note that is not JSON is shown as the text it is.
                    fitted_on: r
                        .get::<_, Option<String>>(6)?
                        .map(|t| serde_json::from_str(&t).unwrap_or(serde_json::Value::String(t))),
                    transform_sha256: r.get(7)?,
                })
            })?
            .collect::<rusqlite::Result<_>>()?;
        // Stored values are checked like user input.
        if let Some(m) = rows.iter().find(|m| m.dim == 0 || m.dim > MAX_DIM) {
            return Err(Error::gallery(
                &self.path,
                format!(
                    "corrupt model record {}: dim {} outside 1..={MAX_DIM}",
                    m.id, m.dim
                ),
            ));
        }
        let hex = |s: &str| s.len() == 64 && s.bytes().all(|b| b.is_ascii_hexdigit());
        if let Some(m) = rows.iter().find(|m| !hex(&m.file_sha256)) {
            return Err(Error::gallery(
                &self.path,
                format!(
                    "corrupt model record {}: file_sha256 '{}' is not a sha256",
                    m.id,
                    m.file_sha256.escape_debug()
                ),
            ));
        }
        Ok(rows)
    }

    /// The model queries use: `id` when given, else the gallery's default (last embedded).
    pub fn query_model(&self, id: Option<&str>) -> Result<ModelRow> {
        let models = self.models()?;
        let want = match id {
            Some(i) => Some(i.to_string()),
            None => self.default_model()?,
        };
        let found = match &want {
            Some(w) => models.iter().find(|m| &m.id == w),
            None => models.last(),
        };
        let names = || {
            models
                .iter()
                .map(|m| m.id.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        };
        match found {
            Some(m) if m.embedded > 0 => Ok(m.clone()),
            Some(m) => Err(Error::gallery(
                &self.path,
                format!("has no embeddings of model {} yet (run skyfix embed)", m.id),
            )),
            None if want.is_some() && !models.is_empty() => Err(Error::gallery(
                &self.path,
                format!(
                    "has no embeddings of model {} (it has: {})",
                    want.unwrap_or_default(),
                    names()
                ),
            )),
            None => Err(Error::gallery(
                &self.path,
                "has no embeddings (run skyfix embed, or build with --model)",
            )),
        }
    }

    /// Ids of the tiles without a vector of `model`, ascending.
    pub fn unembedded_tiles(&self, model: &str) -> Result<Vec<i64>> {
        let mut st = self.conn.prepare(
            "SELECT t.id FROM tiles t WHERE NOT EXISTS
               (SELECT 1 FROM embeddings e WHERE e.model_id = ?1 AND e.tile_id = t.id)
             ORDER BY t.id",
        )?;
        let ids = st
            .query_map([model], |r| r.get(0))?
            .collect::<rusqlite::Result<_>>()?;
        Ok(ids)
    }

    /// Number of vectors of `model`.
    pub fn embedding_count(&self, model: &str) -> Result<i64> {
        Ok(self.conn.query_row(
            "SELECT count(*) FROM embeddings WHERE model_id = ?1",
            [model],
            |r| r.get(0),
        )?)
    }

    /// Writes vectors of `model` in one transaction, registering the model (and its
    /// transform) first when the gallery does not know it yet and making it the default for
    /// queries. Vectors already present are left as they are, so a batch replayed after a
    /// crash (or written by a concurrent run) adds nothing twice; returns how many this call
    /// stored.
    pub fn write_embeddings(&mut self, model: &NewModel, rows: &[VectorRow]) -> Result<usize> {
        let mut stored = 0;
        let tx = self.conn.transaction()?;
        tx.execute(
            "INSERT OR IGNORE INTO models (id, dim, file_sha256, manifest) VALUES (?1, ?2, ?3, ?4)",
            params![
                model.id,
                model.dim as i64,
                model.file_sha256,
                model.manifest
            ],
        )?;
        if let Some(t) = &model.transform {
            tx.execute(
                "INSERT OR IGNORE INTO transforms (model_id, sha256, data, fitted_on)
                 VALUES (?1, ?2, ?3, ?4)",
                params![model.id, t.sha256, t.data, t.fitted_on],
            )?;
        }
        set_default_model(&tx, &model.id)?;
        {
            let mut ins = tx.prepare_cached(
                "INSERT OR IGNORE INTO embeddings (tile_id, model_id, vector) VALUES (?1, ?2, ?3)",
            )?;
            let mut pat = tx.prepare_cached(
                "INSERT OR IGNORE INTO patches (tile_id, model_id, grid, dim, data)
                 VALUES (?1, ?2, ?3, ?4, ?5)",
            )?;
            for r in rows {
                stored += ins.execute(params![r.tile_id, model.id, to_blob(&r.vector)])?;
                if let Some(p) = &r.patches {
                    let (g, d) = (p.grid as i64, p.dim as i64);
                    pat.execute(params![r.tile_id, model.id, g, d, i8_blob(&p.data)])?;
                }
            }
        }
        if !rows.is_empty() {
            tx.execute(
                "UPDATE models SET generation = generation + 1 WHERE id = ?1",
                [&model.id],
            )?;
        }
        tx.commit()?;
        Ok(stored)
    }

    /// The stored record of model `id`, if any.
    pub fn model(&self, id: &str) -> Result<Option<ModelRow>> {
        Ok(self.models()?.into_iter().find(|m| m.id == id))
    }

    /// Streams every vector of `model` with its tile's metadata, in tile id order. A vector
    /// of the wrong length is an error naming the gallery and the tile.
    pub fn for_each_vector(
        &self,
        model: &ModelRow,
        mut f: impl FnMut(StoredVector<'_>) -> Result<()>,
    ) -> Result<()> {
        let mut st = self.conn.prepare(
            "SELECT t.id, t.lat, t.lon, ep.label, t.scale, e.vector
             FROM embeddings e JOIN tiles t ON t.id = e.tile_id JOIN epochs ep ON ep.id = t.epoch_id
             WHERE e.model_id = ?1 ORDER BY t.id",
        )?;
        let mut rows = st.query([&model.id])?;
        while let Some(r) = rows.next()? {
            let id: i64 = r.get(0)?;
            let blob = r.get_ref(5)?.as_blob().map_err(rusqlite::Error::from)?;
            if blob.len() != model.dim * 4 {
                return Err(Error::gallery(
                    &self.path,
                    format!(
                        "embedding of tile {id} has {} bytes, not {}",
                        blob.len(),
                        model.dim * 4
                    ),
                ));
            }
            let epoch = r.get_ref(3)?.as_str().map_err(rusqlite::Error::from)?;
            let v = StoredVector {
                id,
                lat: r.get(1)?,
                lon: r.get(2)?,
                epoch,
                scale: r.get(4)?,
                blob,
            };
            if !(v.lat.abs() <= 90.0 && v.lon.abs() <= 180.0 && v.scale > 0.0) {
                return Err(Error::gallery(
                    &self.path,
                    format!(
                        "tile {id} has a corrupt centre or scale ({}, {}, scale {})",
                        v.lat, v.lon, v.scale
                    ),
                ));
            }
            f(v)?;
        }
        Ok(())
    }

    /// The stored transform of `model` (encoded bytes and sha256), if it has one.
    pub fn transform(&self, model: &str) -> Result<Option<StoredTransform>> {
        Ok(self
            .conn
            .query_row(
                "SELECT sha256, data, fitted_on FROM transforms WHERE model_id = ?1",
                [model],
                |r| {
                    Ok(StoredTransform {
                        sha256: r.get(0)?,
                        data: r.get(1)?,
                        fitted_on: r.get(2)?,
                    })
                },
            )
            .optional()?)
    }

    /// The patch descriptors of tile `id` for `model`, if stored.
    pub fn patches(&self, model: &str, id: i64) -> Result<Option<Patches>> {
        let row: Option<(i64, i64, Vec<u8>)> = self
            .conn
            .prepare_cached(
                "SELECT grid, dim, data FROM patches WHERE model_id = ?1 AND tile_id = ?2",
            )?
            .query_row(params![model, id], |r| {
                Ok((r.get(0)?, r.get(1)?, r.get(2)?))
            })
            .optional()?;
        row.map(|(grid, dim, blob)| self.checked_patches(model, id, grid, dim, &blob))
            .transpose()
    }

    fn checked_patches(
        &self,
        model: &str,
        id: i64,
        grid: i64,
        dim: i64,
        blob: &[u8],
    ) -> Result<Patches> {
        let ok = (1..=MAX_GRID as i64).contains(&grid)
            && (1..=MAX_PATCH_DIM as i64).contains(&dim)
            && blob.len() as i64 == grid * grid * dim;
        if !ok {
            return Err(Error::gallery(
                &self.path,
                format!("corrupt patch descriptors of tile {id} (model {model})"),
            ));
        }
        Ok(Patches {
            grid: grid as usize,
            dim: dim as usize,
            data: blob.iter().map(|b| *b as i8).collect(),
        })
    }

    /// Streams the patch descriptors of every tile of `model`, in tile id order; a record of
    /// the wrong size is an error naming the gallery and the tile.
    pub fn for_each_patches(
        &self,
        model: &str,
        mut f: impl FnMut(i64, Patches) -> Result<()>,
    ) -> Result<()> {
        let mut st = self.conn.prepare(
            "SELECT tile_id, grid, dim, data FROM patches WHERE model_id = ?1 ORDER BY tile_id",
        )?;
        let mut rows = st.query([model])?;
        while let Some(r) = rows.next()? {
            let id: i64 = r.get(0)?;
            let (grid, dim): (i64, i64) = (r.get(1)?, r.get(2)?);
            let blob = r.get_ref(3)?.as_blob().map_err(rusqlite::Error::from)?;
            f(id, self.checked_patches(model, id, grid, dim, blob)?)?;
        }
        Ok(())
    }

    /// The vector of tile `id` for `model`, if stored.
    pub fn vector(&self, model: &str, id: i64) -> Result<Option<Vec<f32>>> {
        let b: Option<Vec<u8>> = self
            .conn
            .query_row(
                "SELECT vector FROM embeddings WHERE model_id = ?1 AND tile_id = ?2",
                params![model, id],
                |r| r.get(0),
            )
            .optional()?;
        Ok(b.map(|b| from_blob(&b)))
    }
}
