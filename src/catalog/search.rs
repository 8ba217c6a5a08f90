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
        Ok(self
            .search_many(&[(q, filter, k)], model_id, scan)?
            .remove(0))
    }

    /// [`Catalog::search`] of many queries (vector, filter, k): each shard is opened and
    /// its vectors loaded once for all of them.
    pub fn search_many(
        &self,
        queries: &[(&[f32], &Filter, usize)],
        model_id: &str,
        scan: Scan,
    ) -> Result<Vec<Vec<ShardHit>>> {
        for (_, f, _) in queries {
            if let Some(e) = f.epochs.iter().find(|e| !self.epochs.contains(e)) {
                let has = self.epochs.join(", ");
                return Err(Error::invalid("epoch", e, format!("the catalog has {has}")));
            }
        }
        let reached =
            |s: &CatalogShard, f: &Filter| self.shards_for(f).iter().any(|r| r.index == s.index);
        let per_shard: Vec<Vec<Vec<ShardHit>>> = self
            .shards
            .par_iter()
            .filter(|s| queries.iter().any(|(_, f, _)| reached(s, f)))
            .map(|s| {
                let asked: Vec<Option<(&[f32], &Filter, usize)>> = queries
                    .iter()
                    .map(|&(q, f, k)| reached(s, f).then_some((q, f, k)))
                    .collect();
                self.search_shard(s, &asked, model_id, scan)
            })
            .collect::<Result<_>>()?;
        let mut out: Vec<Vec<ShardHit>> = vec![Vec::new(); queries.len()];
        for shard in per_shard {
            for (all, hits) in out.iter_mut().zip(shard) {
                all.extend(hits);
            }
        }
        for (hits, (_, _, k)) in out.iter_mut().zip(queries) {
            hits.sort_by(|a, b| {
                b.score
                    .total_cmp(&a.score)
                    .then_with(|| a.epoch.cmp(&b.epoch))
                    .then(a.scale.total_cmp(&b.scale))
                    .then((a.row, a.col).cmp(&(b.row, b.col)))
            });
            hits.truncate(*k);
        }
        Ok(out)
    }

    /// One shard's top k of each query it is asked (None: not asked) among the cells it
    /// owns.
    fn search_shard(
        &self,
        s: &CatalogShard,
        queries: &[Option<(&[f32], &Filter, usize)>],
        model_id: &str,
        scan: Scan,
    ) -> Result<Vec<Vec<ShardHit>>> {
        let store = self.open(s)?;
        let model = store.query_model(Some(model_id))?;
        let mut index = VectorIndex::load(&store, &model)?;
        index.set_scan(scan);
        let mut out = Vec::with_capacity(queries.len());
        for q in queries {
            let mut hits = Vec::new();
            if let Some((q, filter, k)) = q {
                for h in index.search(q, *k, filter)? {
                    let (row, col) = store.tile_cell(h.id)?;
                    if !s.owns(row, col) {
                        continue;
                    }
                    let t = index.hit(h.row);
                    hits.push(ShardHit {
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
            }
            out.push(hits);
        }
        Ok(out)
    }
}
