//! Reads routed through a catalog: a neighbour search opens only the shards whose tiles can
//! lie within its radius, and keeps a tile only from the shard that owns its cell, so a
//! cell in two shards' overlap counts once and the answers are the unsharded gallery's.

use serde::Serialize;

use super::{Catalog, CatalogShard};
use crate::error::{Error, Result};
use crate::geo;
use crate::store::NearTile;

/// A tile found through a catalog: the shard it was read from, and its id there.
#[derive(Debug, Clone, Serialize)]
pub struct ShardTile {
    #[serde(flatten)]
    pub tile: NearTile,
    pub shard: usize,
}

impl CatalogShard {
    /// Whether this shard owns the cell (row, col).
    pub fn owns(&self, row: i64, col: i64) -> bool {
        (self.core.rows[0]..self.core.rows[1]).contains(&row)
            && (self.core.cols[0]..self.core.cols[1]).contains(&col)
    }
}

impl Catalog {
    /// The shards whose tiles may lie within `radius_m` of (lat, lon).
    pub fn shards_near(&self, lat: f64, lon: f64, radius_m: f64) -> Vec<&CatalogShard> {
        let b = geo::radius_bbox(lat, lon, radius_m);
        self.shards
            .iter()
            .filter(|s| s.bbox.intersects(&b))
            .collect()
    }

    /// Tiles whose centre is within `radius_m` of (lat, lon), nearest first, at most `k`:
    /// the answer of [`crate::store::Store::near`] on the unsharded gallery, ties broken by
    /// epoch, scale and cell.
    pub fn near(
        &self,
        lat: f64,
        lon: f64,
        radius_m: f64,
        k: Option<usize>,
    ) -> Result<Vec<ShardTile>> {
        if !(radius_m.is_finite() && radius_m >= 0.0) {
            return Err(Error::invalid("radius-m", radius_m, "must be >= 0"));
        }
        let mut out = Vec::new();
        for s in self.shards_near(lat, lon, radius_m) {
            let hits = self.open(s)?.near(lat, lon, radius_m, None)?;
            out.extend(
                hits.into_iter()
                    .filter(|t| s.owns(t.row, t.col))
                    .map(|tile| ShardTile {
                        tile,
                        shard: s.index,
                    }),
            );
        }
        out.sort_by(|a, b| {
            let (a, b) = (&a.tile, &b.tile);
            a.distance_m
                .total_cmp(&b.distance_m)
                .then_with(|| a.epoch.cmp(&b.epoch))
                .then(a.scale.total_cmp(&b.scale))
                .then((a.row, a.col).cmp(&(b.row, b.col)))
        });
        if let Some(k) = k {
            out.truncate(k);
        }
        Ok(out)
    }

    /// The `k` tiles with centres nearest to (lat, lon), growing the radius until `k` lie
    /// within it (or the whole Earth has been searched).
    pub fn nearest(&self, lat: f64, lon: f64, k: usize) -> Result<Vec<ShardTile>> {
        if k == 0 {
            return Ok(Vec::new());
        }
        crate::store::spatial::nearest_by_radius(k, |r| self.near(lat, lon, r, None))
    }
}
