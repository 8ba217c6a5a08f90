//! The gallery database: schema (from `migrations/`), the checks that a file is a skyfix
//! gallery, and the short queries the commands need. Writes go through [`writer`].

pub mod vectors;
pub mod writer;

use std::path::{Path, PathBuf};

use rusqlite::{params, Connection, OpenFlags, OptionalExtension};
use serde::Serialize;

use crate::error::{Error, Result};
use crate::geo::BBox;
use crate::grid::Grid;
use crate::mosaic::Resampling;

/// `PRAGMA application_id` of a skyfix gallery ("SKYF").
pub const APPLICATION_ID: i32 = 0x534B_5946;

/// Schema migrations, applied in order; `PRAGMA user_version` records how many ran.
pub const MIGRATIONS: &[(&str, &str)] = &[
    (
        "0001_gallery",
        include_str!("../../migrations/0001_gallery.sql"),
    ),
    (
        "0002_embeddings",
        include_str!("../../migrations/0002_embeddings.sql"),
    ),
    (
        "0003_classes",
        include_str!("../../migrations/0003_classes.sql"),
    ),
];

/// Latest schema version this build knows.
pub fn schema_version() -> i32 {
    MIGRATIONS.len() as i32
}

/// Tile image encoding inside the database.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum TileFormat {
    Jpeg,
    Png,
    Webp,
}

impl TileFormat {
    pub fn name(self) -> &'static str {
        match self {
            TileFormat::Jpeg => "jpeg",
            TileFormat::Png => "png",
            TileFormat::Webp => "webp",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "jpeg" | "jpg" => Some(TileFormat::Jpeg),
            "png" => Some(TileFormat::Png),
            "webp" => Some(TileFormat::Webp),
            _ => None,
        }
    }
}

/// Parameters fixed when a gallery is created; every later build must agree with them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GalleryParams {
    pub zoom: u8,
    pub spacing_m: f64,
    pub tile_px: u32,
    pub out_px: u32,
    pub format: TileFormat,
    pub resampling: Resampling,
    pub origin_lat: f64,
    pub origin_lon: f64,
}

impl GalleryParams {
    pub fn grid(&self) -> Grid {
        Grid {
            origin_lat: self.origin_lat,
            origin_lon: self.origin_lon,
            spacing_m: self.spacing_m,
        }
    }

    fn to_pairs(self) -> Vec<(&'static str, String)> {
        vec![
            ("zoom", self.zoom.to_string()),
            ("spacing_m", self.spacing_m.to_string()),
            ("tile_px", self.tile_px.to_string()),
            ("out_px", self.out_px.to_string()),
            ("format", self.format.name().to_string()),
            ("resampling", self.resampling.gdal_name().to_string()),
            ("origin_lat", self.origin_lat.to_string()),
            ("origin_lon", self.origin_lon.to_string()),
        ]
    }
}

/// An open gallery.
pub struct Store {
    pub conn: Connection,
    pub path: PathBuf,
}

fn not_skyfix(path: &Path, why: impl ToString) -> Error {
    Error::NotSkyfixDb {
        path: path.to_path_buf(),
        why: why.to_string(),
    }
}

/// What an existing file at a DB path is.
enum Probe {
    /// No file, or an empty one: a new gallery may be created there.
    New,
    /// A skyfix gallery at schema `version`.
    Skyfix(i32),
}

fn probe(path: &Path) -> Result<Probe> {
    match std::fs::metadata(path) {
        Err(_) => return Ok(Probe::New),
        Ok(m) if m.is_dir() => return Err(not_skyfix(path, "is a directory")),
        Ok(m) if m.len() == 0 => return Ok(Probe::New),
        Ok(_) => {}
    }
    let conn = Connection::open_with_flags(
        path,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| not_skyfix(path, format!("cannot be opened ({e})")))?;
    let app: i32 = conn
        .query_row("PRAGMA application_id", [], |r| r.get(0))
        .map_err(|_| not_skyfix(path, "is not an SQLite database"))?;
    if app != APPLICATION_ID {
        return Err(not_skyfix(path, "is not a skyfix database"));
    }
    let version: i32 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    if version > schema_version() {
        return Err(not_skyfix(
            path,
            format!(
                "has schema version {version}, newer than this skyfix ({}); upgrade skyfix",
                schema_version()
            ),
        ));
    }
    Ok(Probe::Skyfix(version))
}

impl Store {
    /// Checks `path` without changing it: Ok(true) for an existing gallery, Ok(false) when a
    /// new one may be created there, Err when the file is something else.
    pub fn check(path: &Path) -> Result<bool> {
        Ok(matches!(probe(path)?, Probe::Skyfix(_)))
    }

    /// Opens an existing gallery for reading.
    pub fn open_read(path: &Path) -> Result<Store> {
        match probe(path)? {
            Probe::New => Err(not_skyfix(
                path,
                "no such gallery (build one with skyfix build)",
            )),
            Probe::Skyfix(v) if v < schema_version() => {
                // An older schema: open writable once to migrate it.
                Store::open_write(path)
            }
            Probe::Skyfix(_) => {
                let conn = Connection::open_with_flags(
                    path,
                    OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
                )?;
                conn.busy_timeout(std::time::Duration::from_secs(10))?;
                Ok(Store {
                    conn,
                    path: path.to_path_buf(),
                })
            }
        }
    }

    /// Opens (creating when absent) a gallery for writing, applying pending migrations.
    pub fn open_write(path: &Path) -> Result<Store> {
        probe(path)?;
        let mut conn = Connection::open(path)?;
        conn.busy_timeout(std::time::Duration::from_secs(30))?;
        conn.pragma_update(None, "journal_mode", "WAL")?;
        conn.pragma_update(None, "synchronous", "NORMAL")?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        let version: i32 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
        if (version as usize) < MIGRATIONS.len() {
            let tx = conn.transaction()?;
            for (_, sql) in &MIGRATIONS[version as usize..] {
                tx.execute_batch(sql)?;
            }
            tx.pragma_update(None, "application_id", APPLICATION_ID)?;
            tx.pragma_update(None, "user_version", schema_version())?;
            tx.commit()?;
        }
        Ok(Store {
            conn,
            path: path.to_path_buf(),
        })
    }

    /// The gallery's fixed parameters, or None for a gallery nothing was built into yet.
    pub fn params(&self) -> Result<Option<GalleryParams>> {
        let get = |k: &str| -> Result<Option<String>> {
            Ok(self
                .conn
                .query_row("SELECT value FROM gallery WHERE key = ?1", [k], |r| {
                    r.get(0)
                })
                .optional()?)
        };
        let Some(zoom) = get("zoom")? else {
            return Ok(None);
        };
        let bad = |k: &str| Error::gallery(&self.path, format!("corrupt gallery parameter {k}"));
        let num = |k: &str| -> Result<f64> {
            get(k)?
                .and_then(|v| v.parse::<f64>().ok())
                .ok_or_else(|| bad(k))
        };
        Ok(Some(GalleryParams {
            zoom: zoom.parse().map_err(|_| bad("zoom"))?,
            spacing_m: num("spacing_m")?,
            tile_px: num("tile_px")? as u32,
            out_px: num("out_px")? as u32,
            format: get("format")?
                .and_then(|f| TileFormat::parse(&f))
                .ok_or_else(|| bad("format"))?,
            resampling: get("resampling")?
                .and_then(|f| Resampling::parse(&f))
                .ok_or_else(|| bad("resampling"))?,
            origin_lat: num("origin_lat")?,
            origin_lon: num("origin_lon")?,
        }))
    }

    /// Records the parameters of a new gallery (inside the caller's transaction).
    pub fn set_params(conn: &Connection, p: &GalleryParams) -> Result<()> {
        for (k, v) in p.to_pairs() {
            conn.execute(
                "INSERT OR REPLACE INTO gallery(key, value) VALUES (?1, ?2)",
                params![k, v],
            )?;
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

    /// Summary of what the gallery holds.
    pub fn summary(&self) -> Result<Summary> {
        let params = self.params()?;
        let mut epochs = Vec::new();
        let mut st = self
            .conn
            .prepare("SELECT id, label, created_at FROM epochs ORDER BY label")?;
        let rows: Vec<(i64, String, String)> = st
            .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?
            .collect::<rusqlite::Result<_>>()?;
        for (id, label, created_at) in rows {
            let mut ms = self.conn.prepare(
                "SELECT path, srs, width, height FROM mosaics WHERE epoch_id = ?1 ORDER BY id",
            )?;
            let mosaics = ms
                .query_map([id], |r| {
                    Ok(MosaicRow {
                        path: r.get(0)?,
                        srs: r.get(1)?,
                        width: r.get(2)?,
                        height: r.get(3)?,
                    })
                })?
                .collect::<rusqlite::Result<_>>()?;
            let mut sc = self.conn.prepare(
                "SELECT s.scale, (SELECT count(*) FROM tiles t WHERE t.epoch_id = ?1 AND t.scale = s.scale),
                        (SELECT count(*) FROM skipped k WHERE k.epoch_id = ?1 AND k.scale = s.scale)
                 FROM (SELECT scale FROM tiles WHERE epoch_id = ?1
                       UNION SELECT scale FROM skipped WHERE epoch_id = ?1) s ORDER BY s.scale",
            )?;
            let scales = sc
                .query_map([id], |r| {
                    Ok(ScaleCount {
                        scale: r.get(0)?,
                        tiles: r.get(1)?,
                        skipped: r.get(2)?,
                    })
                })?
                .collect::<rusqlite::Result<Vec<_>>>()?;
            epochs.push(EpochSummary {
                epoch: label,
                created_at,
                tiles: scales.iter().map(|s| s.tiles).sum(),
                skipped: scales.iter().map(|s| s.skipped).sum(),
                scales,
                mosaics,
            });
        }
        let (n, bbox) = self.conn.query_row(
            "SELECT count(*), min(lat), min(lon), max(lat), max(lon) FROM tiles",
            [],
            |r| {
                let n: i64 = r.get(0)?;
                let b = if n > 0 {
                    Some(BBox {
                        min_lat: r.get(1)?,
                        min_lon: r.get(2)?,
                        max_lat: r.get(3)?,
                        max_lon: r.get(4)?,
                    })
                } else {
                    None
                };
                Ok((n, b))
            },
        )?;
        let footprint = self.conn.query_row(
            "SELECT min(min_lat), min(min_lon), max(max_lat), max(max_lon) FROM tiles_rtree",
            [],
            |r| {
                Ok(match r.get::<_, Option<f64>>(0)? {
                    Some(a) => Some(BBox {
                        min_lat: a,
                        min_lon: r.get(1)?,
                        max_lat: r.get(2)?,
                        max_lon: r.get(3)?,
                    }),
                    None => None,
                })
            },
        )?;
        let mut scales: Vec<f64> = epochs
            .iter()
            .flat_map(|e| e.scales.iter().map(|s| s.scale))
            .collect();
        scales.sort_by(f64::total_cmp);
        scales.dedup();
        let models = self.models()?;
        Ok(Summary {
            models,
            db: self.path.display().to_string(),
            schema_version: schema_version(),
            zoom: params.map(|p| p.zoom),
            params,
            scales,
            tiles: n,
            epochs,
            centres_bbox: bbox,
            footprint_bbox: footprint,
        })
    }

    /// Streams every tile's metadata, ordered by id, to `f`.
    pub fn for_each_tile(
        &self,
        filter: &TileFilter,
        mut f: impl FnMut(TileRow) -> Result<()>,
    ) -> Result<()> {
        let mut sql = String::from(
            "SELECT t.id, e.label, t.scale, t.lat, t.lon, t.width_m, t.px, t.z, t.x, t.y,
                    t.row, t.col, m.path, t.format, t.nodata
             FROM tiles t JOIN epochs e ON e.id = t.epoch_id JOIN mosaics m ON m.id = t.mosaic_id
             WHERE 1=1",
        );
        let mut args: Vec<rusqlite::types::Value> = Vec::new();
        if let Some(e) = &filter.epoch {
            sql.push_str(" AND e.label = ?");
            args.push(e.clone().into());
        }
        if let Some(s) = filter.scale {
            sql.push_str(" AND abs(t.scale - ?) < 1e-9");
            args.push(s.into());
        }
        sql.push_str(" ORDER BY t.id");
        let mut st = self.conn.prepare(&sql)?;
        let mut rows = st.query(rusqlite::params_from_iter(args))?;
        while let Some(r) = rows.next()? {
            f(TileRow {
                id: r.get(0)?,
                epoch: r.get(1)?,
                scale: r.get(2)?,
                lat: r.get(3)?,
                lon: r.get(4)?,
                width_m: r.get(5)?,
                px: r.get(6)?,
                z: r.get(7)?,
                x: r.get(8)?,
                y: r.get(9)?,
                row: r.get(10)?,
                col: r.get(11)?,
                mosaic: r.get(12)?,
                format: r.get(13)?,
                nodata: r.get(14)?,
            })?;
        }
        Ok(())
    }

    /// The encoded image of tile `id` and its format.
    pub fn tile_image(&self, id: i64) -> Result<(Vec<u8>, String)> {
        self.conn
            .query_row("SELECT image, format FROM tiles WHERE id = ?1", [id], |r| {
                Ok((r.get(0)?, r.get(1)?))
            })
            .optional()?
            .ok_or_else(|| {
                Error::NotFound(format!("no tile with id {id} in {}", self.path.display()))
            })
    }
}

/// Which tiles a listing returns.
#[derive(Debug, Default, Clone)]
pub struct TileFilter {
    pub epoch: Option<String>,
    pub scale: Option<f64>,
}

/// One tile's metadata (everything but the image).
#[derive(Debug, Clone, Serialize)]
pub struct TileRow {
    pub id: i64,
    pub epoch: String,
    pub scale: f64,
    pub lat: f64,
    pub lon: f64,
    pub width_m: f64,
    pub px: u32,
    pub z: u8,
    pub x: u32,
    pub y: u32,
    pub row: i64,
    pub col: i64,
    pub mosaic: String,
    pub format: String,
    pub nodata: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MosaicRow {
    pub path: String,
    pub srs: String,
    pub width: i64,
    pub height: i64,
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
    pub models: Vec<vectors::ModelRow>,
}
