//! `skyfix build`: mosaics -> grid cells x scales x epochs -> tiles in the gallery.
//!
//! Everything that can be checked is checked before the database is touched (mosaics,
//! parameters, the database itself). Cells are cut in parallel (rayon) in fixed-size chunks,
//! in a fixed order; one writer thread commits each chunk in one transaction. Cells already
//! in the gallery (as tiles, or as skipped cells) are not cut again, so a rerun adds nothing
//! and a killed build resumes where its last commit ended.

pub mod plan;
pub mod shards;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::grid;
use crate::imagery::encode_tile;
use crate::imagery::TileFormat;
use crate::interrupt;
use crate::mosaic::{self, MosaicInfo, Resampling};
use crate::progress::Progress;
use crate::store::epochs::check_map_accuracy;
use crate::store::params::{check_out_px, check_spacing, check_tile_px, check_zoom};
use crate::store::writer::{GalleryWriter, NewEpoch, NewMosaic, NewTile, Record, SkipRule};
use crate::store::{GalleryParams, Store};
use crate::value::{self, Bound};

/// Default scales: DenseUAV's small/middle/big crops (640/768/896 px of 768).
pub const DEFAULT_SCALES: [f64; 3] = [0.75, 1.0, 1.25];
/// Tile side at a given zoom: 768 px is about 80 m at zoom 20.
pub const DEFAULT_TILE_PX: u32 = 768;

/// One `--mosaic PATH@EPOCH`.
#[derive(Debug, Clone, PartialEq)]
pub struct MosaicSpec {
    pub path: PathBuf,
    pub epoch: String,
}

impl MosaicSpec {
    /// Parses `PATH@EPOCH`; without `@EPOCH` the epoch is the file's stem.
    pub fn parse(s: &str) -> Result<Self> {
        let (path, epoch) = match s.rsplit_once('@') {
            Some((p, e)) if !p.is_empty() => (p.to_string(), e.to_string()),
            _ => {
                let stem = Path::new(s)
                    .file_stem()
                    .map(|x| x.to_string_lossy().into_owned())
                    .unwrap_or_default();
                (s.to_string(), stem)
            }
        };
        if epoch.trim().is_empty() {
            return Err(Error::invalid(
                "mosaic",
                s,
                "epoch label is empty (use PATH@EPOCH)",
            ));
        }
        Ok(MosaicSpec {
            path: PathBuf::from(path),
            epoch,
        })
    }
}

/// One `--map-accuracy-m`: how accurately the imagery of this build's epochs (or of one) is
/// georeferenced, as the radius holding 95% of its position errors (CE95), metres.
#[derive(Debug, Clone, PartialEq)]
pub struct MapAccuracySpec {
    /// The epoch it is stated for; None: every epoch of the build.
    pub epoch: Option<String>,
    pub ce95_m: f64,
}

impl MapAccuracySpec {
    /// Parses `M` (every epoch) or `EPOCH=M` (that epoch); the range is checked with the
    /// other options.
    pub fn parse(s: &str) -> Result<Self> {
        let bad = || {
            Error::invalid(
                "map-accuracy-m",
                s.escape_debug(),
                "expected M or EPOCH=M (metres, 95% of errors)",
            )
        };
        let (epoch, m) = match s.rsplit_once('=') {
            Some((e, _)) if e.trim().is_empty() => return Err(bad()),
            Some((e, m)) => (Some(e.to_string()), m),
            None => (None, s),
        };
        let ce95_m = m.trim().parse::<f64>().map_err(|_| bad())?;
        Ok(MapAccuracySpec { epoch, ce95_m })
    }
}

/// What to build. `None` means: the gallery's value, or the default for a new gallery.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    pub db: PathBuf,
    pub mosaics: Vec<MosaicSpec>,
    pub zoom: Option<u8>,
    /// Without `zoom`, a new gallery takes the zoom nearest the finest mosaic's resolution
    /// ([`plan::auto_zoom`], the default) instead of 20.
    pub auto_zoom: bool,
    pub spacing_m: Option<f64>,
    pub tile_px: Option<u32>,
    pub scales: Vec<f64>,
    pub out_px: Option<u32>,
    pub format: Option<TileFormat>,
    pub resampling: Option<Resampling>,
    /// Cells whose tile is more than this share no-data are skipped.
    pub max_nodata: f64,
    /// A colour that also counts as no-data (e.g. white collars).
    pub fill_rgb: Option<[u8; 3]>,
    /// Stated map accuracies (`--map-accuracy-m`), recorded with the epochs: an epoch's own
    /// one wins over one for every epoch, a later one over an earlier; an epoch without
    /// one keeps what the gallery stores.
    pub map_accuracy: Vec<MapAccuracySpec>,
    /// Cells per transaction.
    pub batch: usize,
    /// The parameters of a plan (`build --plan`): a new gallery takes them, origin
    /// included, instead of deriving them from the mosaics.
    pub fixed: Option<GalleryParams>,
    /// Only the cells of this window (a plan's shard, margin included).
    pub window: Option<grid::CellWindow>,
    /// The plan's shard this build is, recorded in a new gallery and checked against an
    /// existing one's.
    pub stamp: Option<crate::store::ShardStamp>,
}

impl BuildOptions {
    pub fn new(db: impl Into<PathBuf>, mosaics: Vec<MosaicSpec>) -> Self {
        BuildOptions {
            db: db.into(),
            mosaics,
            zoom: None,
            auto_zoom: true,
            spacing_m: None,
            tile_px: None,
            scales: DEFAULT_SCALES.to_vec(),
            out_px: None,
            format: None,
            resampling: None,
            max_nodata: 0.3,
            fill_rgb: None,
            map_accuracy: Vec::new(),
            batch: 64,
            fixed: None,
            window: None,
            stamp: None,
        }
    }
}

/// Counts for one (epoch, scale).
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct ScaleReport {
    pub epoch: String,
    pub scale: f64,
    /// Tiles written by this run.
    pub written: u64,
    /// Cells skipped by this run for too much no-data.
    pub skipped: u64,
    /// Cells already in the gallery before this run (tiles or skipped).
    pub existing: u64,
}

/// What `skyfix build --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct BuildReport {
    pub db: String,
    pub zoom: u8,
    pub spacing_m: f64,
    pub tile_px: u32,
    pub out_px: u32,
    pub written: u64,
    pub skipped: u64,
    pub existing: u64,
    pub seconds: f64,
    pub per_scale: Vec<ScaleReport>,
}

/// Largest scale a tile may have (a tile of scale s covers tile-px * s pixels).
pub const MAX_SCALE: f64 = 64.0;
/// Most cells per transaction (`--batch`).
pub const MAX_BATCH: usize = 4096;

fn validate(o: &BuildOptions) -> Result<()> {
    if o.mosaics.is_empty() {
        return Err(Error::invalid(
            "mosaic",
            "",
            "at least one --mosaic is needed",
        ));
    }
    for m in &o.mosaics {
        value::label("epoch", &m.epoch)?;
    }
    o.zoom.map(check_zoom).transpose()?;
    o.spacing_m.map(check_spacing).transpose()?;
    if o.scales.is_empty() {
        return Err(Error::invalid("scales", "", "at least one scale is needed"));
    }
    for &s in &o.scales {
        value::number("scale", s, Bound::Excl(0.0), Bound::Incl(MAX_SCALE))?;
    }
    o.tile_px.map(check_tile_px).transpose()?;
    o.out_px.map(check_out_px).transpose()?;
    value::number(
        "max-nodata",
        o.max_nodata,
        Bound::Incl(0.0),
        Bound::Incl(1.0),
    )?;
    value::count("batch", o.batch, 1, MAX_BATCH)?;
    for a in &o.map_accuracy {
        check_map_accuracy(a.ce95_m)?;
        if let Some(e) = a
            .epoch
            .as_ref()
            .filter(|e| !o.mosaics.iter().any(|m| &m.epoch == *e))
        {
            let mut epochs: Vec<&str> = o.mosaics.iter().map(|m| m.epoch.as_str()).collect();
            epochs.sort_unstable();
            epochs.dedup();
            return Err(Error::invalid(
                "map-accuracy-m",
                format!("{}={}", e.escape_debug(), a.ce95_m),
                format!(
                    "epoch {} is not built by this run (its --mosaic epochs: {})",
                    e.escape_debug(),
                    epochs.join(", ")
                ),
            ));
        }
    }
    Ok(())
}

/// The map accuracy this build states for epoch `label`, if any.
fn map_accuracy_of(o: &BuildOptions, label: &str) -> Option<f64> {
    let last = |own: bool| {
        o.map_accuracy
            .iter()
            .rev()
            .find(|a| a.epoch.as_deref().map_or(!own, |e| own && e == label))
            .map(|a| a.ce95_m)
    };
    last(true).or_else(|| last(false))
}

/// The options with each scale once (`1,1,1.0` is one scale), in the order given.
fn unique_scales(o: &BuildOptions) -> BuildOptions {
    let mut scales: Vec<f64> = Vec::with_capacity(o.scales.len());
    for &s in &o.scales {
        if !scales.iter().any(|x| x.to_bits() == s.to_bits()) {
            scales.push(s);
        }
    }
    BuildOptions {
        scales,
        ..o.clone()
    }
}

/// Merges the requested parameters with the gallery's, refusing any that disagree.
fn resolve_params(
    o: &BuildOptions,
    existing: Option<GalleryParams>,
    mosaics: &[MosaicInfo],
    db: &Path,
) -> Result<GalleryParams> {
    if let Some(p) = existing {
        let clash = |flag: &str, have: String, want: String| {
            Error::gallery(
                db,
                format!(
                    "was built with --{flag} {have}; this build asks for {want} (use a new --db)"
                ),
            )
        };
        if let Some(z) = o.zoom.filter(|&z| z != p.zoom) {
            return Err(clash("zoom", p.zoom.to_string(), z.to_string()));
        }
        if let Some(s) = o.spacing_m.filter(|&s| s != p.spacing_m) {
            return Err(clash("spacing-m", p.spacing_m.to_string(), s.to_string()));
        }
        if let Some(t) = o.tile_px.filter(|&t| t != p.tile_px) {
            return Err(clash("tile-px", p.tile_px.to_string(), t.to_string()));
        }
        if let Some(t) = o.out_px.filter(|&t| t != p.out_px) {
            return Err(clash("out-px", p.out_px.to_string(), t.to_string()));
        }
        if let Some(f) = o.format.filter(|&f| f != p.format) {
            return Err(clash("format", p.format.to_string(), f.to_string()));
        }
        if let Some(r) = o.resampling.filter(|&r| r != p.resampling) {
            return Err(clash(
                "resampling",
                p.resampling.gdal_name().into(),
                r.gdal_name().into(),
            ));
        }
        if let Some(f) = o
            .fixed
            .filter(|f| (f.origin_lat, f.origin_lon) != (p.origin_lat, p.origin_lon))
        {
            return Err(Error::gallery(
                db,
                format!(
                    "has its grid origin at {},{}; the plan's is at {},{} (use a new --db)",
                    p.origin_lat, p.origin_lon, f.origin_lat, f.origin_lon
                ),
            ));
        }
        return Ok(p);
    }
    if let Some(f) = o.fixed {
        return Ok(f);
    }
    let bbox = mosaics
        .iter()
        .map(|m| m.bbox)
        .reduce(|a, b| a.union(&b))
        .expect("at least one mosaic");
    // A zoom chosen from the mosaic takes its tile side from that zoom; a given one, 768 px.
    let (zoom, tile_px) = match o.zoom {
        None if o.auto_zoom => {
            let z = plan::auto_zoom(mosaics);
            (z, plan::auto_tile_px(z))
        }
        z => (z.unwrap_or(20), DEFAULT_TILE_PX),
    };
    Ok(GalleryParams {
        zoom,
        spacing_m: o.spacing_m.unwrap_or(20.0),
        tile_px: o.tile_px.unwrap_or(tile_px),
        out_px: o.out_px.unwrap_or(256),
        format: o.format.unwrap_or(TileFormat::Jpeg),
        resampling: o.resampling.unwrap_or(Resampling::Cubic),
        origin_lat: bbox.min_lat,
        origin_lon: bbox.min_lon,
    })
}

/// The mosaics of one epoch in this build.
struct EpochPlan {
    label: String,
    mosaics: Vec<MosaicInfo>,
    bbox: BBox,
}

/// One grid cell at one scale of one epoch, to be cut.
#[derive(Debug, Clone, Copy)]
struct Task {
    epoch: usize,
    scale_idx: usize,
    cell: grid::Cell,
}

/// Inspects every mosaic (before anything is written) and groups them by epoch; mosaics of
/// one epoch must have the same bands.
fn plan_epochs(o: &BuildOptions) -> Result<(Vec<MosaicInfo>, Vec<EpochPlan>)> {
    let mut infos = Vec::with_capacity(o.mosaics.len());
    for m in &o.mosaics {
        infos.push(mosaic::inspect(&m.path, o.fill_rgb)?);
    }
    let mut by_epoch: BTreeMap<String, Vec<MosaicInfo>> = BTreeMap::new();
    for (spec, info) in o.mosaics.iter().zip(&infos) {
        let list = by_epoch.entry(spec.epoch.clone()).or_default();
        if list.iter().any(|m| m.path == info.path) {
            continue;
        }
        if let Some(first) = list.first() {
            if first.bands != info.bands || first.rgb_bands != info.rgb_bands {
                return Err(Error::mosaic(
                    &info.path,
                    format!(
                        "has {} bands, unlike {} ({} bands) of the same epoch {}",
                        info.bands,
                        first.path.display(),
                        first.bands,
                        spec.epoch
                    ),
                ));
            }
        }
        list.push(info.clone());
    }
    let plans = by_epoch
        .into_iter()
        .map(|(label, mosaics)| {
            let bbox = mosaics
                .iter()
                .map(|m| m.bbox)
                .reduce(|a, b| a.union(&b))
                .expect("an epoch has a mosaic");
            EpochPlan {
                label,
                mosaics,
                bbox,
            }
        })
        .collect();
    Ok((infos, plans))
}

/// The number of grid cells of each epoch, counted without listing them: a spacing that
/// puts more than [`grid::MAX_CELLS`] into an epoch's mosaics is refused (estimated from the
/// extent first, so an absurd spacing costs nothing), and an epoch whose mosaics hold no
/// grid centre is an error.
fn count_cells(
    plans: &[EpochPlan],
    params: &GalleryParams,
    window: Option<grid::CellWindow>,
) -> Result<Vec<u64>> {
    let grid = params.grid();
    let too_many = |p: &EpochPlan, n: String| {
        Error::invalid(
            "spacing-m",
            params.spacing_m,
            format!(
                "puts {n} grid cells into the mosaics of epoch {}, more than the {} one build cuts per epoch (use a larger --spacing-m, or build the area in parts)",
                p.label,
                grid::MAX_CELLS
            ),
        )
    };
    let mut counts = Vec::with_capacity(plans.len());
    for p in plans {
        let area = match window {
            Some(w) => w.bbox(&grid).and_then(|b| b.intersection(&p.bbox)),
            None => Some(p.bbox),
        };
        let estimate = area.map_or(0.0, |b| grid.estimate(&b));
        if estimate > grid::MAX_CELLS as f64 {
            return Err(too_many(p, format!("about {estimate:.3e}")));
        }
        let n: u64 = cells_of(grid, p.bbox, window).map(|r| r.len() as u64).sum();
        if n > grid::MAX_CELLS {
            return Err(too_many(p, n.to_string()));
        }
        // A shard may hold no cell of some epoch; a whole build must hold one of each.
        if n == 0 && window.is_none() {
            return Err(Error::mosaic(
                &p.mosaics[0].path,
                format!(
                    "covers nothing: no grid centre ({} m spacing) falls inside it",
                    params.spacing_m
                ),
            ));
        }
        counts.push(n);
    }
    Ok(counts)
}

/// The cells of `bbox` (in `window`, when the build has one), row by row.
fn cells_of(
    grid: grid::Grid,
    bbox: BBox,
    window: Option<grid::CellWindow>,
) -> Box<dyn Iterator<Item = Vec<grid::Cell>>> {
    match window {
        Some(w) => Box::new(grid.rows_in_window(bbox, w)),
        None => Box::new(grid.rows_in(bbox)),
    }
}

/// The epochs and mosaics as the gallery records them, with this build's skip rule and
/// stated map accuracies.
fn new_epochs(plans: &[EpochPlan], o: &BuildOptions) -> Vec<NewEpoch> {
    plans
        .iter()
        .map(|p| NewEpoch {
            label: p.label.clone(),
            mosaics: p
                .mosaics
                .iter()
                .map(|m| NewMosaic {
                    path: m.path.display().to_string(),
                    srs: m.srs_name.clone(),
                    width: m.width as u64,
                    height: m.height as u64,
                    bbox: m.bbox,
                })
                .collect(),
            skip_rule: Some(SkipRule {
                max_nodata: o.max_nodata,
                fill_rgb: o.fill_rgb,
            }),
            map_accuracy_m: map_accuracy_of(o, &p.label),
        })
        .collect()
}

/// Walks every cell of every (epoch, scale) in order, row by row: cells already in the
/// gallery count as existing, the others are handed to `send` in chunks of `o.batch`.
/// Memory holds one row and one chunk, whatever the grid's size.
fn walk(
    o: &BuildOptions,
    plans: &[EpochPlan],
    params: &GalleryParams,
    epoch_ids: &[i64],
    reports: &mut [ScaleReport],
    progress: &dyn Progress,
    send: &mut Send,
) -> Result<()> {
    let reader = Store::open_read(&o.db)?;
    let mut chunk = Vec::with_capacity(o.batch);
    for (ei, p) in plans.iter().enumerate() {
        for (si, &scale) in o.scales.iter().enumerate() {
            for row in cells_of(params.grid(), p.bbox, o.window) {
                let Some(first) = row.first() else { continue };
                let done = reader.done_cols(epoch_ids[ei], scale, first.row)?;
                for cell in row {
                    if done.contains(&cell.col) {
                        reports[ei * o.scales.len() + si].existing += 1;
                        progress.advance(1);
                        continue;
                    }
                    chunk.push(Task {
                        epoch: ei,
                        scale_idx: si,
                        cell,
                    });
                    if chunk.len() == o.batch {
                        send(&mut chunk)?;
                    }
                }
            }
        }
    }
    if !chunk.is_empty() {
        send(&mut chunk)?;
    }
    Ok(())
}

/// An empty report per (epoch, scale), in walking order.
fn empty_reports(plans: &[EpochPlan], scales: &[f64]) -> Vec<ScaleReport> {
    plans
        .iter()
        .flat_map(|p| {
            scales.iter().map(|&scale| ScaleReport {
                epoch: p.label.clone(),
                scale,
                ..Default::default()
            })
        })
        .collect()
}

/// Runs a build. `progress` advances once per cell.
pub fn build(o: &BuildOptions, progress: &dyn Progress) -> Result<BuildReport> {
    let t0 = Instant::now();
    let o = &unique_scales(o);
    validate(o)?;
    let (infos, plans) = plan_epochs(o)?;
    // The database, still read-only.
    let existing_params = if Store::check(&o.db)? {
        let store = Store::open_read(&o.db)?;
        store.check_source(None)?;
        store.check_stamp(o.stamp.as_ref())?;
        store.params()?
    } else {
        None
    };
    let params = resolve_params(o, existing_params, &infos, &o.db)?;
    let cells = count_cells(&plans, &params, o.window)?;
    // Now write: schema, parameters, epochs and mosaics, in one transaction.
    let (writer, ids) = GalleryWriter::open(
        &o.db,
        &params,
        None,
        o.stamp.as_ref(),
        &new_epochs(&plans, o),
    )?;
    progress.start(cells.iter().sum::<u64>() * o.scales.len() as u64);
    let mut reports = empty_reports(&plans, &o.scales);
    let cut = |t: &Task| -> Result<Record> {
        let p = &plans[t.epoch];
        cut_cell(
            t,
            p,
            &params,
            o,
            ids.epoch_ids[t.epoch],
            &ids.mosaic_ids[t.epoch],
        )
    };
    let walker = |reports: &mut Vec<ScaleReport>, send: &mut Send| {
        walk(o, &plans, &params, &ids.epoch_ids, reports, progress, send)
    };
    cut_and_write(
        writer,
        o.scales.len(),
        &mut reports,
        &walker,
        &cut,
        progress,
    )?;
    if o.stamp.is_some() {
        Store::open_write(&o.db)?.mark_shard_complete()?;
    }
    progress.finish();
    Ok(BuildReport {
        db: o.db.display().to_string(),
        zoom: params.zoom,
        spacing_m: params.spacing_m,
        tile_px: params.tile_px,
        out_px: params.out_px,
        written: reports.iter().map(|r| r.written).sum(),
        skipped: reports.iter().map(|r| r.skipped).sum(),
        existing: reports.iter().map(|r| r.existing).sum(),
        seconds: t0.elapsed().as_secs_f64(),
        per_scale: reports,
    })
}

/// A chunk of cut cells on their way to the writer: (report index, record).
type Chunk = Vec<(usize, Record)>;
/// Takes each chunk of cells to cut.
type Send<'a> = dyn FnMut(&mut Vec<Task>) -> Result<()> + 'a;
/// Walks the cells, handing chunks to a [`Send`].
type Walk<'a> = dyn Fn(&mut Vec<ScaleReport>, &mut Send) -> Result<()> + 'a;

/// Walks the cells (see [`walk`]), cuts each chunk in parallel (in order) and commits it
/// from one writer thread, which counts what each commit really stored: cells a concurrent
/// build wrote first count as existing, not written. An interruption stops at the next chunk
/// boundary, after everything sent so far is committed.
fn cut_and_write(
    writer: GalleryWriter,
    n_scales: usize,
    reports: &mut Vec<ScaleReport>,
    walk: &Walk,
    cut: &(dyn Fn(&Task) -> Result<Record> + Sync),
    progress: &dyn Progress,
) -> Result<()> {
    let (tx, rx) = std::sync::mpsc::sync_channel::<Chunk>(2);
    let n_reports = reports.len();
    let thread = std::thread::spawn(move || write_chunks(writer, rx, n_reports));
    let mut send = |chunk: &mut Vec<Task>| -> Result<()> {
        interrupt::check()?;
        let records: Vec<Record> = chunk
            .par_iter()
            .map(|t| {
                let r = cut(t);
                progress.advance(1);
                r
            })
            .collect::<Result<_>>()?;
        let msg: Chunk = chunk
            .drain(..)
            .map(|t| t.epoch * n_scales + t.scale_idx)
            .zip(records)
            .collect();
        // A closed channel means the writer failed; its error is reported below.
        tx.send(msg)
            .map_err(|_| Error::Failed("the gallery writer stopped".into()))
    };
    let walked = walk(reports, &mut send);
    drop(tx);
    rayon::broadcast(|_| mosaic::close_thread_datasets());
    let tallies = thread.join().expect("writer thread panicked")?;
    walked?;
    for (r, [written, skipped, existing]) in reports.iter_mut().zip(tallies) {
        r.written += written;
        r.skipped += skipped;
        r.existing += existing;
    }
    Ok(())
}

/// The writer thread: commits each chunk and counts, per report, the tiles and skipped cells
/// it stored and the cells it found already stored.
fn write_chunks(
    mut writer: GalleryWriter,
    rx: std::sync::mpsc::Receiver<Chunk>,
    n_reports: usize,
) -> Result<Vec<[u64; 3]>> {
    let mut tallies = vec![[0u64; 3]; n_reports];
    for chunk in rx {
        let (at, records): (Vec<usize>, Vec<Record>) = chunk.into_iter().unzip();
        let stored = writer.write_batch(&records)?;
        for ((i, r), stored) in at.into_iter().zip(&records).zip(stored) {
            let slot = match (stored, r) {
                (true, Record::Tile(_)) => 0,
                (true, Record::Skipped { .. }) => 1,
                (false, _) => 2,
            };
            tallies[i][slot] += 1;
        }
    }
    writer.finish();
    Ok(tallies)
}

fn cut_cell(
    t: &Task,
    plan: &EpochPlan,
    params: &GalleryParams,
    o: &BuildOptions,
    epoch_id: i64,
    mosaic_ids: &[i64],
) -> Result<Record> {
    let scale = o.scales[t.scale_idx];
    let fp = grid::footprint(t.cell.lat, t.cell.lon, params.zoom, params.tile_px, scale);
    let (sources, ids): (Vec<PathBuf>, Vec<i64>) = plan
        .mosaics
        .iter()
        .zip(mosaic_ids)
        .filter(|(m, _)| m.bbox.intersects(&fp.bbox))
        .map(|(m, &id)| (m.path.clone(), id))
        .unzip();
    let skipped = |nodata| Record::Skipped {
        epoch_id,
        scale,
        row: t.cell.row,
        col: t.cell.col,
        nodata,
    };
    if sources.is_empty() {
        return Ok(skipped(1.0));
    }
    let win = mosaic::cut_window(
        &sources,
        fp.merc,
        params.out_px as usize,
        params.resampling,
        plan.mosaics[0].rgb_bands,
        o.fill_rgb,
        1, // tiles are cut in parallel, one thread each
    )?;
    let nodata = win.nodata_fraction();
    if nodata > o.max_nodata {
        return Ok(skipped(nodata));
    }
    let image = encode_tile(&win.rgb, win.size as u32, params.format)
        .map_err(|e| Error::mosaic(&sources[0], format!("cannot encode tile: {e}")))?;
    let (x, y) = geo::tile_xyz(t.cell.lat, t.cell.lon, params.zoom);
    Ok(Record::Tile(NewTile {
        epoch_id,
        scale,
        row: t.cell.row,
        col: t.cell.col,
        lat: t.cell.lat,
        lon: t.cell.lon,
        width_m: fp.width_m,
        z: params.zoom,
        x,
        y,
        mosaic_id: ids[0],
        px: params.out_px,
        format: params.format,
        nodata,
        image,
        bbox: fp.bbox,
        class: None,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_accuracy_flags() {
        let spec = |s: &str| MapAccuracySpec::parse(s).unwrap();
        assert_eq!(
            spec("6"),
            MapAccuracySpec {
                epoch: None,
                ce95_m: 6.0
            }
        );
        assert_eq!(spec("2009=3").epoch.as_deref(), Some("2009"));
        assert_eq!(spec("a=b=2.5").epoch.as_deref(), Some("a=b"));
        for bad in ["", "x", "=3", "2009=", "2009=x"] {
            assert!(MapAccuracySpec::parse(bad).is_err(), "{bad}");
        }
        let mosaic = |e: &str| MosaicSpec {
            path: "m.tif".into(),
            epoch: e.into(),
        };
        let mut o = BuildOptions::new("g.sqlite", vec![mosaic("2009"), mosaic("2020")]);
        o.map_accuracy = vec![spec("2009=3"), spec("6"), spec("8")];
        assert_eq!(
            map_accuracy_of(&o, "2009"),
            Some(3.0),
            "the epoch's own wins"
        );
        assert_eq!(map_accuracy_of(&o, "2020"), Some(8.0), "the later one wins");
        assert!(validate(&o).is_ok());
        o.map_accuracy.push(spec("2011=5"));
        let e = validate(&o).unwrap_err();
        assert_eq!(e.kind(), crate::ErrorKind::InvalidValue);
        assert!(e.to_string().contains("2011=5"), "{e}");
        o.map_accuracy = Vec::new();
        assert_eq!(map_accuracy_of(&o, "2009"), None);
    }
}
