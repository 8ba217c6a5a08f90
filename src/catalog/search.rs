//! Global searches through a catalog: the query's vector is searched in every shard its
//! filter can reach, in parallel; each shard keeps its top k among the cells it owns, and
//! the merged top k is the unsharded gallery's (a shard's tiles are a subset of the whole,
//! so a tile of the global top k is in its owner's top k).

use rayon::prelude::*;
use serde::Serialize;

use super::{Catalog, CatalogShard};
use crate::error::{Error, Result};
use crate::index::{Filter, Region, Scan, VectorIndex};

/// A search hit through a catalog: the shard it was read from, and its id there.
#[derive(Debug, Clone, Serialize)]
pub struct ShardHit {
    pub id: i64,
    pub lat: f64,
    pub lon: f64,
    pub epoch: String,
    pub scale: f64,
    pub score: f32,
    pub shard: usize,
    #[serde(skip)]
    pub row: i64,
    #[serde(skip)]
    pub col: i64,
}

impl Catalog {
    /// The shards whose tiles the filter's region can hold (all without a region).
    pub fn shards_for(&self, f: &Filter) -> Vec<&CatalogShard> {
        match &f.region {
            None => self.shards.iter().collect(),
            Some(Region::Circle { lat, lon, radius_m }) => self.shards_near(*lat, *lon, *radius_m),
            Some(Region::Box(b)) => self
                .shards
                .iter()
                .filter(|s| s.bbox.intersects(b))
                .collect(),
        }
    }

    /// The `k` tiles most similar to `q` (model `model_id`) that pass `filter`, best first:
    /// the unsharded gallery's hits, equal scores ordered by epoch, scale and cell.
    pub fn search(
        &self,
        q: &[f32],
        model_id: &str,
        k: usize,
        filter: &Filter,
        scan: Scan,
    ) -> Result<Vec<ShardHit>> {
        if let Some(e) = filter.epochs.iter().find(|e| !self.epochs.contains(e)) {
            let has = self.epochs.join(", ");
            return Err(Error::invalid("epoch", e, format!("the catalog has {has}")));
        }
        let per_shard: Vec<Vec<ShardHit>> = self
            .shards_for(filter)
            .par_iter()
            .map(|s| self.search_shard(s, q, model_id, k, filter, scan))
            .collect::<Result<_>>()?;
        let mut hits: Vec<ShardHit> = per_shard.into_iter().flatten().collect();
        hits.sort_by(|a, b| {
            b.score
                .total_cmp(&a.score)
                .then_with(|| a.epoch.cmp(&b.epoch))
                .then(a.scale.total_cmp(&b.scale))
                .then((a.row, a.col).cmp(&(b.row, b.col)))
        });
        hits.truncate(k);
        Ok(hits)
    }

    /// One shard's top `k` among the cells it owns.
    fn search_shard(
        &self,
        s: &CatalogShard,
        q: &[f32],
        model_id: &str,
        k: usize,
        filter: &Filter,
        scan: Scan,
    ) -> Result<Vec<ShardHit>> {
        let store = self.open(s)?;
        let model = store.query_model(Some(model_id))?;
        let mut index = VectorIndex::load(&store, &model)?;
        index.set_scan(scan);
        let mut out = Vec::new();
        for h in index.search(q, k, filter)? {
            let (row, col) = store.tile_cell(h.id)?;
            if !s.owns(row, col) {
                continue;
            }
            let t = index.hit(h.row);
            out.push(ShardHit {
                id: h.id,
                lat: t.lat,
                lon: t.lon,
                epoch: t.epoch.to_string(),
                scale: t.scale,
                score: h.score,
                shard: s.index,
                row,
                col,
            });
        }
        Ok(out)
    }
}
