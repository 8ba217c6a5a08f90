//! Models and embeddings in the gallery, and the nearest-coordinate lookup (R*Tree).

use rusqlite::{params, Connection, OptionalExtension};
use serde::Serialize;

use super::Store;
use crate::error::{Error, Result};
use crate::geo;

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
}

/// A tile near a coordinate.
#[derive(Debug, Clone, Serialize)]
pub struct NearTile {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub epoch: String,
    pub scale: f64,
    pub distance_m: f64,
}

impl Store {
    /// Every model with embeddings in the gallery.
    pub fn models(&self) -> Result<Vec<ModelRow>> {
        let mut st = self.conn.prepare(
            "SELECT m.id, m.dim, m.file_sha256, m.manifest, m.generation,
                    (SELECT count(*) FROM embeddings e WHERE e.model_id = m.id)
             FROM models m ORDER BY m.created_at, m.id",
        )?;
        let rows = st
            .query_map([], |r| {
                Ok(ModelRow {
                    id: r.get(0)?,
                    dim: r.get::<_, i64>(1)? as usize,
                    file_sha256: r.get(2)?,
                    manifest: r.get(3)?,
                    generation: r.get(4)?,
                    embedded: r.get(5)?,
                })
            })?
            .collect::<rusqlite::Result<_>>()?;
        Ok(rows)
    }

    /// The model queries use: `id` when given, else the gallery's default (last embedded).
    pub fn query_model(&self, id: Option<&str>) -> Result<ModelRow> {
        let models = self.models()?;
        let want = match id {
            Some(i) => Some(i.to_string()),
            None => self
                .conn
                .query_row(
                    "SELECT value FROM gallery WHERE key = 'default_model'",
                    [],
                    |r| r.get(0),
                )
                .optional()?,
        };
        let found = match &want {
            Some(w) => models.iter().find(|m| &m.id == w),
            None => models.last(),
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
                    want.unwrap(),
                    models
                        .iter()
                        .map(|m| m.id.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )),
            None => Err(Error::gallery(
                &self.path,
                "has no embeddings (run skyfix embed, or build with --model)",
            )),
        }
    }

    /// Tiles whose centre is within `radius_m` of (lat, lon), nearest first, at most `k`
    /// (all with `k = None`). The R*Tree holds footprints, which contain their centres, so
    /// a footprint query over the radius's bounding box finds every candidate.
    pub fn near(
        &self,
        lat: f64,
        lon: f64,
        radius_m: f64,
        k: Option<usize>,
    ) -> Result<Vec<NearTile>> {
        near_in(&self.conn, lat, lon, radius_m, k)
    }

    /// The `k` tiles with centres nearest to (lat, lon), growing the search radius until
    /// `k` are found or the whole gallery is covered.
    pub fn nearest(&self, lat: f64, lon: f64, k: usize) -> Result<Vec<NearTile>> {
        if k == 0 {
            return Ok(Vec::new());
        }
        let mut r = 50.0;
        loop {
            let hits = near_in(&self.conn, lat, lon, r, None)?;
            // Every tile within r is found, so the k nearest are final once k lie within r;
            // past half the Earth's circumference everything has been seen.
            if hits.len() >= k || r > 2.1e7 {
                return Ok(hits.into_iter().take(k).collect());
            }
            r *= 4.0;
        }
    }
}

fn near_in(
    conn: &Connection,
    lat: f64,
    lon: f64,
    radius_m: f64,
    k: Option<usize>,
) -> Result<Vec<NearTile>> {
    if !(lat.is_finite() && lon.is_finite() && (-90.0..=90.0).contains(&lat)) {
        return Err(Error::invalid(
            "lat,lon",
            format!("{lat},{lon}"),
            "not a position",
        ));
    }
    if !(radius_m.is_finite() && radius_m >= 0.0) {
        return Err(Error::invalid("radius-m", radius_m, "must be >= 0"));
    }
    let dlat = radius_m / geo::metres_per_deg_lat(lat) + 1e-9;
    let dlon = (radius_m / geo::metres_per_deg_lon(lat.clamp(-89.9, 89.9))).min(360.0) + 1e-9;
    let mut st = conn.prepare_cached(
        "SELECT t.id, t.lat, t.lon, e.label, t.scale
         FROM tiles_rtree r JOIN tiles t ON t.id = r.id JOIN epochs e ON e.id = t.epoch_id
         WHERE r.max_lat >= ?1 AND r.min_lat <= ?2 AND r.max_lon >= ?3 AND r.min_lon <= ?4
           AND t.lat BETWEEN ?1 AND ?2 AND t.lon BETWEEN ?3 AND ?4",
    )?;
    let mut out: Vec<NearTile> = st
        .query_map(
            params![lat - dlat, lat + dlat, lon - dlon, lon + dlon],
            |r| {
                Ok(NearTile {
                    id: r.get(0)?,
                    lat: r.get(1)?,
                    lon: r.get(2)?,
                    epoch: r.get(3)?,
                    scale: r.get(4)?,
                    distance_m: 0.0,
                })
            },
        )?
        .collect::<rusqlite::Result<_>>()?;
    for t in &mut out {
        t.distance_m = geo::distance_m(lat, lon, t.lat, t.lon);
    }
    out.retain(|t| t.distance_m <= radius_m);
    out.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m).then(a.id.cmp(&b.id)));
    if let Some(k) = k {
        out.truncate(k);
    }
    Ok(out)
}
