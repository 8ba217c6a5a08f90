//! Epochs and their mosaics, how accurately each epoch's imagery is georeferenced, and the
//! summary of a gallery that `skyfix info` prints.

use std::collections::HashMap;
use std::path::PathBuf;

use rusqlite::OptionalExtension;
use serde::Serialize;

use super::{schema_version, GalleryParams, ModelRow, Store};
use crate::error::{Error, Result};
use crate::geo::BBox;
use crate::value::{self, Bound};

/// The CE95 (metres) assumed for an epoch whose map accuracy was not stated: conservative
/// for orthophotos and NAIP (spec: 6 m at 95%), typical of global satellite basemaps, which
/// are off by a few to tens of metres.
pub const DEFAULT_MAP_ACCURACY_M: f64 = 15.0;

/// CE95 per per-axis sigma, sqrt(-2 ln 0.05): for a circular normal error with per-axis
/// standard deviation s, 95% of errors lie within 2.4477 s.
pub const CE95_PER_SIGMA: f64 = 2.447_746_830_680_816;

/// Largest map accuracy (CE95, metres) a build may state (`--map-accuracy-m`).
pub const MAX_MAP_ACCURACY_M: f64 = 10_000.0;

/// Refuses a map accuracy (CE95, metres) that is not finite, > 0 and <=
/// [`MAX_MAP_ACCURACY_M`] (`--map-accuracy-m`).
pub fn check_map_accuracy(ce95_m: f64) -> Result<f64> {
    value::number(
        "map-accuracy-m",
        ce95_m,
        Bound::Excl(0.0),
        Bound::Incl(MAX_MAP_ACCURACY_M),
    )
}

/// How accurately an epoch's imagery is georeferenced: the horizontal radius holding 95% of
/// its position errors (NSSDA's Accuracy_r, CE95), metres; [`DEFAULT_MAP_ACCURACY_M`] where
/// the gallery does not state it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MapAccuracy {
    pub ce95_m: f64,
    /// The gallery states it (false: the default is assumed).
    pub stated: bool,
}

impl MapAccuracy {
    /// From the epoch's `map_accuracy_m` column: NULL is the default, not stated.
    pub fn from_column(map_accuracy_m: Option<f64>) -> MapAccuracy {
        match map_accuracy_m {
            Some(ce95_m) => MapAccuracy {
                ce95_m,
                stated: true,
            },
            None => MapAccuracy {
                ce95_m: DEFAULT_MAP_ACCURACY_M,
                stated: false,
            },
        }
    }

    /// The per-axis standard deviation, metres, of a circular normal error with this CE95.
    pub fn sigma_m(&self) -> f64 {
        self.ce95_m / CE95_PER_SIGMA
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct MosaicRow {
    pub path: String,
    pub srs: String,
    pub width: i64,
    pub height: i64,
}

impl MosaicRow {
    /// A georeferenced mosaic (pre-cut imports record their images with no CRS).
    pub fn is_georeferenced(&self) -> bool {
        !self.srs.is_empty()
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct ScaleCount {
    pub scale: f64,
    pub tiles: i64,
    pub skipped: i64,
}

#[derive(Debug, Clone, Serialize)]
pub struct EpochSummary {
    pub epoch: String,
    pub created_at: String,
    pub tiles: i64,
    pub skipped: i64,
    pub scales: Vec<ScaleCount>,
    pub mosaics: Vec<MosaicRow>,
    /// How accurately its imagery is georeferenced (CE95, metres), as stored; None: not
    /// stated.
    pub map_accuracy_m: Option<f64>,
    /// The per-axis sigma (metres) that accuracy stands for, from
    /// [`DEFAULT_MAP_ACCURACY_M`] when not stated.
    pub map_sigma_m: f64,
    /// Its refinement features (`skyfix features`), when made.
    pub features: Option<EpochFeatureSummary>,
}

/// An epoch's refinement features as `skyfix info` reports them.
#[derive(Debug, Clone, Serialize)]
pub struct EpochFeatureSummary {
    /// Web Mercator metres per pixel of the grid.
    pub merc_px: f64,
    /// Ground metres per pixel at the middle of the grid.
    pub res_m: f64,
    /// Blocks of the grid, and how many are stored.
    pub blocks: u64,
    pub stored_blocks: u64,
    pub features: u64,
    pub bytes: u64,
    /// Every block of the grid is stored: refinement uses them.
    pub complete: bool,
}

/// What `skyfix info` reports.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub db: String,
    pub schema_version: i32,
    pub zoom: Option<u8>,
    pub params: Option<GalleryParams>,
    pub scales: Vec<f64>,
    pub tiles: i64,
    pub epochs: Vec<EpochSummary>,
    /// Bounding box of tile centres.
    pub centres_bbox: Option<BBox>,
    /// Bounding box of tile footprints.
    pub footprint_bbox: Option<BBox>,
    /// Embedding models and how many tiles each has embedded.
    pub models: Vec<ModelRow>,
    /// The plan and shard it was built as (`build --plan --shard`); absent otherwise.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shard: Option<ShardInfo>,
}

/// `info`'s `shard`: which shard of which plan, and whether its build walked every cell.
#[derive(Debug, Clone, Serialize)]
pub struct ShardInfo {
    pub plan_id: String,
    pub index: usize,
    pub complete: bool,
}

impl Summary {
    /// Each epoch's georeferenced mosaic files (empty for pre-cut imports).
    pub fn epoch_mosaics(&self) -> std::collections::HashMap<String, Vec<PathBuf>> {
        self.epochs
            .iter()
            .map(|e| {
                let paths = e
                    .mosaics
                    .iter()
                    .filter(|m| m.is_georeferenced())
                    .map(|m| PathBuf::from(&m.path))
                    .collect();
                (e.epoch.clone(), paths)
            })
            .collect()
    }
}

/// A (lat, lon) box from four nullable columns (min_lat, min_lon, max_lat, max_lon).
fn bbox_row(r: &rusqlite::Row) -> rusqlite::Result<Option<BBox>> {
    Ok(match r.get::<_, Option<f64>>(0)? {
        Some(a) => Some(BBox {
            min_lat: a,
            min_lon: r.get(1)?,
            max_lat: r.get(2)?,
            max_lon: r.get(3)?,
        }),
        None => None,
    })
}

impl Store {
    /// Refuses an epoch label the gallery does not hold (exit 2), listing the ones it has:
    /// a filter on an unknown epoch would otherwise match nothing without a word.
    pub fn check_epochs<S: AsRef<str>>(&self, labels: &[S]) -> Result<()> {
        for l in labels {
            if self.epoch_id(l.as_ref())?.is_none() {
                let mut st = self
                    .conn
                    .prepare("SELECT label FROM epochs ORDER BY label")?;
                let have: Vec<String> = st
                    .query_map([], |r| r.get(0))?
                    .collect::<rusqlite::Result<_>>()?;
                let why = match have.is_empty() {
                    true => format!("gallery {} has no epochs", self.path.display()),
                    false => format!(
                        "gallery {} has epochs {}",
                        self.path.display(),
                        have.join(", ")
                    ),
                };
                return Err(crate::Error::invalid(
                    "epoch",
                    l.as_ref().escape_debug(),
                    why,
                ));
            }
        }
        Ok(())
    }

    /// Id of epoch `label`, if it exists.
    pub fn epoch_id(&self, label: &str) -> Result<Option<i64>> {
        Ok(self
            .conn
            .query_row("SELECT id FROM epochs WHERE label = ?1", [label], |r| {
                r.get(0)
            })
            .optional()?)
    }

    fn mosaics_of(&self, epoch_id: i64) -> Result<Vec<MosaicRow>> {
        let mut st = self.conn.prepare_cached(
            "SELECT path, srs, width, height FROM mosaics WHERE epoch_id = ?1 ORDER BY id",
        )?;
        let rows = st
            .query_map([epoch_id], |r| {
                Ok(MosaicRow {
                    path: r.get(0)?,
                    srs: r.get(1)?,
                    width: r.get(2)?,
                    height: r.get(3)?,
                })
            })?
            .collect::<rusqlite::Result<_>>()?;
        Ok(rows)
    }

    fn scale_counts(&self, epoch_id: i64) -> Result<Vec<ScaleCount>> {
        let mut st = self.conn.prepare_cached(
            "SELECT s.scale, (SELECT count(*) FROM tiles t WHERE t.epoch_id = ?1 AND t.scale = s.scale),
                    (SELECT count(*) FROM skipped k WHERE k.epoch_id = ?1 AND k.scale = s.scale)
             FROM (SELECT scale FROM tiles WHERE epoch_id = ?1
                   UNION SELECT scale FROM skipped WHERE epoch_id = ?1) s ORDER BY s.scale",
        )?;
        let rows = st
            .query_map([epoch_id], |r| {
                Ok(ScaleCount {
                    scale: r.get(0)?,
                    tiles: r.get(1)?,
                    skipped: r.get(2)?,
                })
            })?
            .collect::<rusqlite::Result<_>>()?;
        Ok(rows)
    }

    /// A stored map accuracy checked like `--map-accuracy-m`: a value no skyfix writes is
    /// an error naming the gallery.
    fn checked_map_accuracy(&self, label: &str, m: Option<f64>) -> Result<Option<f64>> {
        if let Some(v) = m {
            check_map_accuracy(v).map_err(|_| {
                Error::gallery(
                    &self.path,
                    format!("corrupt map accuracy of epoch {label}: {v} m"),
                )
            })?;
        }
        Ok(m)
    }

    /// Every epoch's map accuracy, by label ([`DEFAULT_MAP_ACCURACY_M`], not stated, where
    /// the gallery does not state it).
    pub fn map_accuracy(&self) -> Result<HashMap<String, MapAccuracy>> {
        let mut st = self
            .conn
            .prepare_cached("SELECT label, map_accuracy_m FROM epochs")?;
        let rows: Vec<(String, Option<f64>)> = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
            .collect::<rusqlite::Result<_>>()?;
        rows.into_iter()
            .map(|(label, m)| {
                let a = MapAccuracy::from_column(self.checked_map_accuracy(&label, m)?);
                Ok((label, a))
            })
            .collect()
    }

    /// Every epoch with its mosaics and per-scale counts, by label.
    pub fn epochs(&self) -> Result<Vec<EpochSummary>> {
        let mut st = self
            .conn
            .prepare("SELECT id, label, created_at, map_accuracy_m FROM epochs ORDER BY label")?;
        let rows: Vec<(i64, String, String, Option<f64>)> = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))?
            .collect::<rusqlite::Result<_>>()?;
        let grids = self.feature_grids()?;
        let mut out = Vec::with_capacity(rows.len());
        for (id, label, created_at, map_accuracy_m) in rows {
            let map_accuracy_m = self.checked_map_accuracy(&label, map_accuracy_m)?;
            let scales = self.scale_counts(id)?;
            let features = match grids.iter().find(|g| g.epoch_id == id) {
                Some(g) => {
                    let c = self.feature_counts(g)?;
                    Some(EpochFeatureSummary {
                        merc_px: g.merc_px,
                        res_m: g.res_m(),
                        blocks: g.block_count(),
                        stored_blocks: c.blocks,
                        features: c.features,
                        bytes: c.bytes,
                        complete: g.complete,
                    })
                }
                None => None,
            };
            out.push(EpochSummary {
                epoch: label,
                created_at,
                tiles: scales.iter().map(|s| s.tiles).sum(),
                skipped: scales.iter().map(|s| s.skipped).sum(),
                scales,
                mosaics: self.mosaics_of(id)?,
                map_accuracy_m,
                map_sigma_m: MapAccuracy::from_column(map_accuracy_m).sigma_m(),
                features,
            });
        }
        Ok(out)
    }

    /// Number of tiles and the bounding box of their centres.
    fn centres(&self) -> Result<(i64, Option<BBox>)> {
        Ok(self.conn.query_row(
            "SELECT min(lat), min(lon), max(lat), max(lon), count(*) FROM tiles",
            [],
            |r| Ok((r.get(4)?, bbox_row(r)?)),
        )?)
    }

    /// Bounding box of the tile footprints.
    pub fn footprint(&self) -> Result<Option<BBox>> {
        Ok(self.conn.query_row(
            "SELECT min(min_lat), min(min_lon), max(max_lat), max(max_lon) FROM tiles_rtree",
            [],
            bbox_row,
        )?)
    }

    /// Summary of what the gallery holds.
    pub fn summary(&self) -> Result<Summary> {
        let params = self.params()?;
        let epochs = self.epochs()?;
        let (tiles, centres_bbox) = self.centres()?;
        let mut scales: Vec<f64> = epochs
            .iter()
            .flat_map(|e| e.scales.iter().map(|s| s.scale))
            .collect();
        scales.sort_by(f64::total_cmp);
        scales.dedup();
        Ok(Summary {
            models: self.models()?,
            db: self.path.display().to_string(),
            schema_version: schema_version(),
            zoom: params.map(|p| p.zoom),
            params,
            scales,
            tiles,
            epochs,
            centres_bbox,
            footprint_bbox: self.footprint()?,
            shard: match self.shard_stamp()? {
                Some(st) => Some(ShardInfo {
                    plan_id: st.plan_id,
                    index: st.shard,
                    complete: self.shard_complete()?,
                }),
                None => None,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_accuracy_ce95_and_sigma() {
        assert!((CE95_PER_SIGMA - (-2.0 * 0.05f64.ln()).sqrt()).abs() < 1e-15);
        // 95% of a circular normal (Rayleigh radius) lies within CE95_PER_SIGMA sigmas.
        let p = 1.0 - (-CE95_PER_SIGMA * CE95_PER_SIGMA / 2.0).exp();
        assert!((p - 0.95).abs() < 1e-12, "{p}");
        let none = MapAccuracy::from_column(None);
        assert_eq!((none.ce95_m, none.stated), (DEFAULT_MAP_ACCURACY_M, false));
        let six = MapAccuracy::from_column(Some(6.0));
        assert!(six.stated);
        assert!((six.sigma_m() - 6.0 / 2.447_746_830_680_816).abs() < 1e-12);
        assert!(check_map_accuracy(MAX_MAP_ACCURACY_M).is_ok());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 10_000.5] {
            assert_eq!(
                check_map_accuracy(bad).unwrap_err().kind(),
                crate::ErrorKind::InvalidValue,
                "{bad}"
            );
        }
    }
}
