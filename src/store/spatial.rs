//! Nearest-coordinate lookups: the R*Tree `tiles_rtree` holds tile footprints, which contain
//! their centres, so a footprint query over a radius's bounding box finds every candidate;
//! the exact geodesic distance then decides.

use rusqlite::params;
use serde::Serialize;

use super::Store;
use crate::error::{Error, Result};
use crate::geo;

/// A tile near a coordinate.
#[derive(Debug, Clone, Serialize)]
pub struct NearTile {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub epoch: String,
    pub scale: f64,
    pub distance_m: f64,
    /// Its grid cell (a catalog counts a cell in the shard that owns it).
    #[serde(skip)]
    pub row: i64,
    #[serde(skip)]
    pub col: i64,
}

/// Half the Earth's circumference: beyond it every tile has been seen.
const HALF_EARTH_M: f64 = 2.1e7;

impl Store {
    /// Tiles whose centre is within `radius_m` of (lat, lon), nearest first, at most `k`
    /// (all with `k = None`).
    pub fn near(
        &self,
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
        let b = geo::radius_bbox(lat, lon, radius_m);
        let mut st = self.conn.prepare_cached(
            "SELECT t.id, t.lat, t.lon, e.label, t.scale, t.row, t.col
             FROM tiles_rtree r JOIN tiles t ON t.id = r.id JOIN epochs e ON e.id = t.epoch_id
             WHERE r.max_lat >= ?1 AND r.min_lat <= ?2 AND r.max_lon >= ?3 AND r.min_lon <= ?4
               AND t.lat BETWEEN ?1 AND ?2 AND t.lon BETWEEN ?3 AND ?4",
        )?;
        let mut out: Vec<NearTile> = st
            .query_map(params![b.min_lat, b.max_lat, b.min_lon, b.max_lon], |r| {
                Ok(NearTile {
                    id: r.get(0)?,
                    lat: r.get(1)?,
                    lon: r.get(2)?,
                    epoch: r.get(3)?,
                    scale: r.get(4)?,
                    distance_m: 0.0,
                    row: r.get(5)?,
                    col: r.get(6)?,
                })
            })?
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

    /// The `k` tiles with centres nearest to (lat, lon), growing the search radius until
    /// `k` are found or the whole gallery is covered.
    pub fn nearest(&self, lat: f64, lon: f64, k: usize) -> Result<Vec<NearTile>> {
        if k == 0 {
            return Ok(Vec::new());
        }
        nearest_by_radius(k, |r| self.near(lat, lon, r, None))
    }
}

/// The first `k` of `near(r)` (tiles within r, nearest first) for a radius grown from 50 m
/// until `k` lie within it or the whole Earth is covered: every tile within r is found, so
/// the k nearest are final once k lie within r.
pub fn nearest_by_radius<T>(
    k: usize,
    mut near: impl FnMut(f64) -> Result<Vec<T>>,
) -> Result<Vec<T>> {
    let mut r = 50.0;
    loop {
        let hits = near(r)?;
        if hits.len() >= k || r > HALF_EARTH_M {
            return Ok(hits.into_iter().take(k).collect());
        }
        r *= 4.0;
    }
}
