//! `skyfix plan`: one area cut into shards that separate jobs build (`build --plan --shard`).
//!
//! The partition is a grid of squares fixed in the gallery's own cell grid: shard (i, j)
//! owns the cells of rows `i*S..(i+1)*S` and columns `j*S..(j+1)*S`, `S` cells of
//! `spacing_m` along a side (`--shard-km`). Columns are ground metres along each row's
//! parallel, so every shard is the same size on the ground. Each cell of the area is owned
//! by exactly one shard; a shard also builds a margin of cells around its own, one tile
//! footprint at the largest scale wide, so that any place a query can show (at most one
//! tile's footprint) lies wholly inside the tiles of at least one shard. The overlaps are
//! the same cells, bytes and vectors in both shards; a catalog counts them once.
//!
//! The plan fixes everything a build would otherwise derive from its mosaics (the grid
//! origin above all), so a shard is the same cells, tile bytes and vectors as the same cells
//! of one build of the whole area. Its id is the sha256 of that content: shards of two plans
//! never mix.

use std::path::{Path, PathBuf};

use image::RgbImage;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{plan_epochs, resolve_params, unique_scales, validate, BuildOptions, EpochPlan};
use super::{MapAccuracySpec, MosaicSpec};
use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::grid::{CellWindow, Grid};
use crate::store::{GalleryParams, ShardStamp};
use crate::value::{self, Bound};

/// `format` of a plan file.
pub const PLAN_FORMAT: &str = "skyfix-plan";
/// The plan layout this skyfix reads and writes.
pub const PLAN_VERSION: u32 = 1;
/// Default side of a shard, km.
pub const DEFAULT_SHARD_KM: f64 = 2.0;
/// Most shards one plan holds.
pub const MAX_SHARDS: usize = 100_000;
/// Largest `--shard-km`.
pub const MAX_SHARD_KM: f64 = 1000.0;

/// The model the shards are embedded with: what `--model` named, and its identity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanModel {
    /// As given to `--model`: a shipped model's name or a manifest path.
    pub spec: String,
    pub id: String,
    /// sha256 of the model's ONNX file.
    pub file_sha256: String,
}

/// One `--mosaic PATH@EPOCH` of the plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanMosaic {
    pub path: String,
    pub epoch: String,
}

/// One `--map-accuracy-m` of the plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanAccuracy {
    pub epoch: Option<String>,
    pub ce95_m: f64,
}

/// What every shard is built with, and what makes its content (hashed into the plan's id).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanBuild {
    pub params: GalleryParams,
    pub scales: Vec<f64>,
    pub max_nodata: f64,
    pub fill_rgb: Option<[u8; 3]>,
    pub map_accuracy: Vec<PlanAccuracy>,
    pub mosaics: Vec<PlanMosaic>,
    pub model: Option<PlanModel>,
    /// Grid cells along a shard's side.
    pub shard_cells: i64,
    /// Cells added on every side of a shard's own.
    pub margin_cells: i64,
}

/// One shard: the cells it owns and the cells it builds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    /// (row, column) of the shard in the shard grid.
    pub key: [i64; 2],
    /// The cells it owns.
    pub core: CellWindow,
    /// The cells it builds: its own and the margin's.
    pub window: CellWindow,
    /// A box holding its tiles' centres.
    pub bbox: BBox,
    /// Cells it builds per epoch, in the order of `totals.epochs`.
    pub cells: Vec<u64>,
    /// Cells times scales: the most tiles it cuts.
    pub tiles: u64,
}

/// The plan's totals and the rates they are estimated from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanTotals {
    pub shards: usize,
    /// The epochs, in the order the shards' `cells` list them.
    pub epochs: Vec<String>,
    /// Distinct cells of the area (all epochs).
    pub cells: u64,
    /// Cells the shards build, overlaps counted in each shard.
    pub shard_cells: u64,
    /// `shard_cells / cells`.
    pub overlap: f64,
    /// `shard_cells` times scales: the most tiles the shards cut.
    pub tiles: u64,
    pub largest_shard_tiles: u64,
    /// Estimated size of all shards' tiles, bytes (from a sample's encoded size).
    pub disk_bytes: Option<u64>,
    /// Seconds to cut one tile on one core, measured on a sample of cells.
    pub cut_s_per_tile: Option<f64>,
    /// Seconds to embed one tile on one core, when the model was timed.
    pub embed_s_per_tile: Option<f64>,
    /// CPU-seconds of every shard's job (cut, and embed when timed).
    pub cpu_seconds: Option<f64>,
}

/// A plan file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    pub format: String,
    pub version: u32,
    /// sha256 of `build` and the shards' windows.
    pub id: String,
    pub shard_km: f64,
    /// The margin's width, metres (one tile footprint at the largest scale).
    pub margin_m: f64,
    pub build: PlanBuild,
    pub shards: Vec<Shard>,
    pub totals: PlanTotals,
}

/// What to plan.
#[derive(Debug, Clone)]
pub struct PlanOptions {
    /// The build of the whole area (its `db` is not used).
    pub build: BuildOptions,
    pub shard_km: f64,
    pub model: Option<PlanModel>,
}

/// A plan of `o`, with the tiles of a sample of cells cut to measure the rates (for timing
/// a model).
pub fn make(o: &PlanOptions) -> Result<(Plan, Vec<RgbImage>)> {
    let b = &unique_scales(&o.build);
    validate(b)?;
    value::number(
        "shard-km",
        o.shard_km,
        Bound::Excl(0.0),
        Bound::Incl(MAX_SHARD_KM),
    )?;
    let (infos, epochs) = plan_epochs(b)?;
    let params = resolve_params(b, None, &infos, Path::new("plan"))?;
    let grid = params.grid();
    let area = epochs
        .iter()
        .map(|e| e.bbox)
        .reduce(|a, e| a.union(&e))
        .expect("a plan has a mosaic");
    let shard_cells = ((o.shard_km * 1000.0 / params.spacing_m).round() as i64).max(1);
    let largest = b.scales.iter().copied().fold(0.0, f64::max);
    let widest = grid_footprint_m(&params, largest, &area);
    let margin_cells = (widest / params.spacing_m).ceil() as i64;
    let shards = partition(&grid, &epochs, shard_cells, margin_cells, b.scales.len())?;
    if shards.is_empty() {
        return Err(Error::mosaic(
            &epochs[0].mosaics[0].path,
            format!(
                "covers nothing: no grid centre ({} m spacing) falls inside it",
                params.spacing_m
            ),
        ));
    }
    let sample = super::plan::sample(b, &epochs, &params)?;
    let build = PlanBuild {
        params,
        scales: b.scales.clone(),
        max_nodata: b.max_nodata,
        fill_rgb: b.fill_rgb,
        map_accuracy: b
            .map_accuracy
            .iter()
            .map(|a| PlanAccuracy {
                epoch: a.epoch.clone(),
                ce95_m: a.ce95_m,
            })
            .collect(),
        mosaics: b
            .mosaics
            .iter()
            .map(|m| PlanMosaic {
                path: job_path(&m.path),
                epoch: m.epoch.clone(),
            })
            .collect(),
        model: o.model.clone(),
        shard_cells,
        margin_cells,
    };
    let totals = totals(&shards, &epochs, &grid, &build, &sample);
    let mut plan = Plan {
        format: PLAN_FORMAT.into(),
        version: PLAN_VERSION,
        id: String::new(),
        shard_km: o.shard_km,
        margin_m: margin_cells as f64 * params.spacing_m,
        build,
        shards,
        totals,
    };
    plan.id = plan.content_id();
    Ok((plan, sample.images))
}

/// A mosaic's path as a job elsewhere reads it: a local path made absolute (jobs run in
/// other directories), a GDAL virtual file system path (`/vsis3/...`) as given.
fn job_path(p: &Path) -> String {
    let s = p.display().to_string();
    if s.starts_with("/vsi") {
        return s;
    }
    std::path::absolute(p).map_or(s, |a| a.display().to_string())
}

/// The ground width of the largest tile anywhere in `area`: at the latitude nearest the
/// equator, where a zoom's pixel covers the most ground.
fn grid_footprint_m(p: &GalleryParams, scale: f64, area: &BBox) -> f64 {
    let lat = if area.min_lat > 0.0 {
        area.min_lat
    } else {
        area.max_lat.min(0.0)
    };
    f64::from(p.tile_px) * scale * geo::ground_res(lat, p.zoom)
}

/// The shards that own at least one cell of some epoch, in shard-row then shard-column
/// order, each with the cells it builds.
fn partition(
    grid: &Grid,
    epochs: &[EpochPlan],
    side: i64,
    margin: i64,
    n_scales: usize,
) -> Result<Vec<Shard>> {
    let area = epochs
        .iter()
        .map(|e| e.bbox)
        .reduce(|a, e| a.union(&e))
        .expect("a plan has an epoch");
    let [r0, r1, c0, c1] = grid.index_bounds(&area);
    let (i0, i1) = (r0.div_euclid(side), r1.div_euclid(side));
    let (j0, j1) = (c0.div_euclid(side), c1.div_euclid(side));
    let candidates = (i1 - i0 + 1) as f64 * (j1 - j0 + 1) as f64;
    if candidates > (MAX_SHARDS * 4) as f64 {
        return Err(Error::invalid(
            "shard-km",
            format!("{} cells", side),
            format!("cuts the area into about {candidates:.0} shards, more than {MAX_SHARDS} (use a larger --shard-km)"),
        ));
    }
    let mut shards = Vec::new();
    for i in i0..=i1 {
        for j in j0..=j1 {
            let core = CellWindow {
                rows: [i * side, (i + 1) * side],
                cols: [j * side, (j + 1) * side],
            };
            if epochs
                .iter()
                .all(|e| grid.count_in_window(&e.bbox, core) == 0)
            {
                continue;
            }
            let window = core.grown(margin);
            let cells: Vec<u64> = epochs
                .iter()
                .map(|e| grid.count_in_window(&e.bbox, window))
                .collect();
            let bbox = window
                .bbox(grid)
                .and_then(|w| w.intersection(&area))
                .expect("a shard with cells meets the area");
            shards.push(Shard {
                index: shards.len(),
                key: [i, j],
                core,
                window,
                bbox,
                tiles: cells.iter().sum::<u64>() * n_scales as u64,
                cells,
            });
            if shards.len() > MAX_SHARDS {
                return Err(Error::invalid(
                    "shard-km",
                    format!("{} cells", side),
                    format!("cuts the area into more than {MAX_SHARDS} shards (use a larger --shard-km)"),
                ));
            }
        }
    }
    Ok(shards)
}

/// The plan's totals from its shards and the sample's rates.
fn totals(
    shards: &[Shard],
    epochs: &[EpochPlan],
    grid: &Grid,
    b: &PlanBuild,
    sample: &super::plan::Sample,
) -> PlanTotals {
    let cells: u64 = shards
        .iter()
        .flat_map(|s| epochs.iter().map(|e| grid.count_in_window(&e.bbox, s.core)))
        .sum();
    let shard_cells: u64 = shards.iter().map(|s| s.cells.iter().sum::<u64>()).sum();
    let tiles = shard_cells * b.scales.len() as u64;
    PlanTotals {
        shards: shards.len(),
        epochs: epochs.iter().map(|e| e.label.clone()).collect(),
        cells,
        shard_cells,
        overlap: shard_cells as f64 / cells.max(1) as f64,
        tiles,
        largest_shard_tiles: shards.iter().map(|s| s.tiles).max().unwrap_or(0),
        disk_bytes: sample.bytes_per_tile.map(|b| b * tiles),
        cut_s_per_tile: sample.cut_s_per_tile,
        embed_s_per_tile: None,
        cpu_seconds: sample.cut_s_per_tile.map(|s| s * tiles as f64),
    }
}

impl Plan {
    /// The sha256 of what makes the shards' content: the build and each shard's windows.
    pub fn content_id(&self) -> String {
        let windows: Vec<(usize, [i64; 2], CellWindow, CellWindow)> = self
            .shards
            .iter()
            .map(|s| (s.index, s.key, s.core, s.window))
            .collect();
        let bytes =
            serde_json::to_vec(&(PLAN_VERSION, &self.build, windows)).expect("a plan serialises");
        format!("{:x}", Sha256::digest(bytes))
    }

    /// Adds a model's measured rate to the totals (`plan --model` times a sample).
    pub fn add_embed_rate(&mut self, s_per_tile_core: f64) {
        let t = &mut self.totals;
        t.embed_s_per_tile = Some(s_per_tile_core);
        t.cpu_seconds = t
            .cut_s_per_tile
            .map(|c| (c + s_per_tile_core) * t.tiles as f64);
    }

    /// Reads and checks a plan file: its format, version and id (a plan edited by hand is
    /// refused: its shards would not be the plan's).
    pub fn load(path: &Path) -> Result<Plan> {
        let text = crate::input::read_text(path, crate::input::PLAN)?;
        let plan: Plan = serde_json::from_str(&text)
            .map_err(|e| Error::input(path, format!("not a skyfix plan: {e}")))?;
        if plan.format != PLAN_FORMAT {
            return Err(Error::input(
                path,
                format!("format is '{}', not {PLAN_FORMAT}", plan.format),
            ));
        }
        if plan.version != PLAN_VERSION {
            return Err(Error::input(
                path,
                format!(
                    "is plan version {}; this skyfix reads version {PLAN_VERSION}",
                    plan.version
                ),
            ));
        }
        if plan.content_id() != plan.id {
            return Err(Error::input(
                path,
                format!(
                    "its content does not match its id {} (edited by hand? make it again with skyfix plan)",
                    crate::store::shard::short(&plan.id)
                ),
            ));
        }
        plan.build.params.validate()?;
        Ok(plan)
    }

    /// Shard `k`, or an error naming the plan's range.
    pub fn shard(&self, k: usize) -> Result<&Shard> {
        self.shards.get(k).ok_or_else(|| {
            Error::invalid(
                "shard",
                k,
                format!(
                    "the plan has {} shards: 0..={}",
                    self.shards.len(),
                    self.shards.len() - 1
                ),
            )
        })
    }

    /// The build of shard `k` into `db` (None: the whole area, as one build with the
    /// plan's flags would make it).
    pub fn build_options(&self, db: &Path, shard: Option<usize>) -> Result<BuildOptions> {
        let b = &self.build;
        let mosaics = b
            .mosaics
            .iter()
            .map(|m| MosaicSpec {
                path: PathBuf::from(&m.path),
                epoch: m.epoch.clone(),
            })
            .collect();
        let mut o = BuildOptions::new(db, mosaics);
        let p = b.params;
        o.zoom = Some(p.zoom);
        o.auto_zoom = false;
        o.spacing_m = Some(p.spacing_m);
        o.tile_px = Some(p.tile_px);
        o.out_px = Some(p.out_px);
        o.format = Some(p.format);
        o.resampling = Some(p.resampling);
        o.scales = b.scales.clone();
        o.max_nodata = b.max_nodata;
        o.fill_rgb = b.fill_rgb;
        o.map_accuracy = b
            .map_accuracy
            .iter()
            .map(|a| MapAccuracySpec {
                epoch: a.epoch.clone(),
                ce95_m: a.ce95_m,
            })
            .collect();
        o.fixed = Some(p);
        if let Some(k) = shard {
            let shard = self.shard(k)?;
            o.window = Some(shard.window);
            o.stamp = Some(ShardStamp {
                plan_id: self.id.clone(),
                shard: k,
                core: shard.core,
                shards: self.shards.len(),
            });
        }
        Ok(o)
    }
}
