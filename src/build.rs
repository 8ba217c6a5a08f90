//! `skyfix build`: mosaics -> grid cells x scales x epochs -> tiles in the gallery.
//!
//! Everything that can be checked is checked before the database is touched (mosaics,
//! parameters, the database itself). Cells are cut in parallel (rayon) in fixed-size chunks,
//! in a fixed order; one writer thread commits each chunk in one transaction. Cells already
//! in the gallery (as tiles, or as skipped cells) are not cut again, so a rerun adds nothing
//! and a killed build resumes where its last commit ended.

use std::collections::{BTreeMap, HashSet};
use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use rusqlite::params;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::grid;
use crate::mosaic::{self, MosaicInfo, Resampling};
use crate::store::writer::{self, NewTile, Record};
use crate::store::{GalleryParams, Store, TileFormat};

/// Default scales: DenseUAV's small/middle/big crops (640/768/896 px of 768).
pub const DEFAULT_SCALES: [f64; 3] = [0.75, 1.0, 1.25];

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

/// What to build. `None` means: the gallery's value, or the default for a new gallery.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    pub db: PathBuf,
    pub mosaics: Vec<MosaicSpec>,
    pub zoom: Option<u8>,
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
    /// Cells per transaction.
    pub batch: usize,
}

impl BuildOptions {
    pub fn new(db: impl Into<PathBuf>, mosaics: Vec<MosaicSpec>) -> Self {
        BuildOptions {
            db: db.into(),
            mosaics,
            zoom: None,
            spacing_m: None,
            tile_px: None,
            scales: DEFAULT_SCALES.to_vec(),
            out_px: None,
            format: None,
            resampling: None,
            max_nodata: 0.3,
            fill_rgb: None,
            batch: 64,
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

fn validate(o: &BuildOptions) -> Result<()> {
    if o.mosaics.is_empty() {
        return Err(Error::invalid(
            "mosaic",
            "",
            "at least one --mosaic is needed",
        ));
    }
    if let Some(z) = o.zoom {
        if z > geo::MAX_ZOOM {
            return Err(Error::invalid("zoom", z, "must be within 0..=24"));
        }
    }
    if let Some(s) = o.spacing_m {
        if !(s.is_finite() && s > 0.0) {
            return Err(Error::invalid("spacing-m", s, "must be > 0"));
        }
    }
    if o.scales.is_empty() {
        return Err(Error::invalid("scales", "", "at least one scale is needed"));
    }
    for &s in &o.scales {
        if !(s.is_finite() && s > 0.0) {
            return Err(Error::invalid("scale", s, "must be > 0"));
        }
    }
    if let Some(t) = o.tile_px {
        if t == 0 || t > 16384 {
            return Err(Error::invalid("tile-px", t, "must be within 1..=16384"));
        }
    }
    if let Some(t) = o.out_px {
        if !(8..=4096).contains(&t) {
            return Err(Error::invalid("out-px", t, "must be within 8..=4096"));
        }
    }
    if !(0.0..=1.0).contains(&o.max_nodata) {
        return Err(Error::invalid(
            "max-nodata",
            o.max_nodata,
            "must be within 0..=1",
        ));
    }
    if o.batch == 0 {
        return Err(Error::invalid("batch", 0, "must be > 0"));
    }
    Ok(())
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
            return Err(clash("format", p.format.name().into(), f.name().into()));
        }
        if let Some(r) = o.resampling.filter(|&r| r != p.resampling) {
            return Err(clash(
                "resampling",
                p.resampling.gdal_name().into(),
                r.gdal_name().into(),
            ));
        }
        return Ok(p);
    }
    let bbox = mosaics
        .iter()
        .map(|m| m.bbox)
        .reduce(|a, b| a.union(&b))
        .expect("at least one mosaic");
    Ok(GalleryParams {
        zoom: o.zoom.unwrap_or(20),
        spacing_m: o.spacing_m.unwrap_or(20.0),
        tile_px: o.tile_px.unwrap_or(768),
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

/// Runs a build. `progress` is advanced once per cell; pass a hidden bar to stay quiet.
pub fn build(o: &BuildOptions, progress: &indicatif::ProgressBar) -> Result<BuildReport> {
    let t0 = Instant::now();
    validate(o)?;
    // 1. Mosaics, before anything is written.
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
    // 2. The database, still read-only.
    let exists = Store::check(&o.db)?;
    let existing_params = if exists {
        Store::open_read(&o.db)?.params()?
    } else {
        None
    };
    let params = resolve_params(o, existing_params, &infos, &o.db)?;
    let grid = params.grid();
    let plans: Vec<EpochPlan> = by_epoch
        .into_iter()
        .map(|(label, mosaics)| {
            let bbox = mosaics
                .iter()
                .map(|m| m.bbox)
                .reduce(|a, b| a.union(&b))
                .unwrap();
            EpochPlan {
                label,
                mosaics,
                bbox,
            }
        })
        .collect();
    let mut cells_per_epoch = Vec::with_capacity(plans.len());
    for p in &plans {
        let cells = grid.cells_in(&p.bbox);
        if cells.is_empty() {
            return Err(Error::mosaic(
                &p.mosaics[0].path,
                format!(
                    "covers nothing: no grid centre ({} m spacing) falls inside it",
                    params.spacing_m
                ),
            ));
        }
        cells_per_epoch.push(cells);
    }

    // 3. Now write: schema, parameters, epochs and mosaics, in one transaction.
    let created = !exists;
    let mut store = Store::open_write(&o.db)?;
    let (epoch_ids, mosaic_ids) = match register(&mut store, &params, &plans) {
        Ok(v) => v,
        Err(e) => {
            drop(store);
            if created {
                remove_db(&o.db);
            }
            return Err(e);
        }
    };

    // 4. Cells still to cut.
    let mut reports: Vec<ScaleReport> = Vec::new();
    let mut tasks = Vec::new();
    for (ei, p) in plans.iter().enumerate() {
        let done = done_cells(&store, epoch_ids[ei])?;
        for (si, &scale) in o.scales.iter().enumerate() {
            let mut rep = ScaleReport {
                epoch: p.label.clone(),
                scale,
                ..Default::default()
            };
            for &cell in &cells_per_epoch[ei] {
                if done.contains(&(scale.to_bits(), cell.row, cell.col)) {
                    rep.existing += 1;
                } else {
                    tasks.push(Task {
                        epoch: ei,
                        scale_idx: si,
                        cell,
                    });
                }
            }
            reports.push(rep);
        }
    }
    progress.set_length(tasks.len() as u64);

    // 5. Cut in parallel, write from one thread.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Vec<Record>>(2);
    let mut conn = store.conn;
    let writer = std::thread::spawn(move || -> Result<()> {
        for batch in rx {
            writer::write_batch(&mut conn, &batch)?;
        }
        conn.pragma_update(None, "wal_checkpoint", "TRUNCATE").ok();
        Ok(())
    });
    let cut = |t: &Task| -> Result<Record> {
        let p = &plans[t.epoch];
        cut_cell(t, p, &params, o, epoch_ids[t.epoch], &mosaic_ids[t.epoch])
    };
    let mut failure = None;
    for chunk in tasks.chunks(o.batch) {
        let records: Result<Vec<Record>> = chunk
            .par_iter()
            .map(|t| {
                let r = cut(t);
                progress.inc(1);
                r
            })
            .collect();
        match records {
            Ok(recs) => {
                for (t, r) in chunk.iter().zip(&recs) {
                    let rep = &mut reports[t.epoch * o.scales.len() + t.scale_idx];
                    match r {
                        Record::Tile(_) => rep.written += 1,
                        Record::Skipped { .. } => rep.skipped += 1,
                    }
                }
                if tx.send(recs).is_err() {
                    break; // the writer failed; its error is reported below
                }
            }
            Err(e) => {
                failure = Some(e);
                break;
            }
        }
    }
    drop(tx);
    rayon::broadcast(|_| mosaic::close_thread_datasets());
    let wrote = writer.join().expect("writer thread panicked");
    if let Some(e) = failure {
        return Err(e);
    }
    wrote?;
    progress.finish_and_clear();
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

pub fn remove_db(db: &Path) {
    for suffix in ["", "-wal", "-shm", "-journal"] {
        let mut p = db.as_os_str().to_owned();
        p.push(suffix);
        let _ = std::fs::remove_file(PathBuf::from(p));
    }
}

/// Records parameters (new gallery), epochs and mosaics; returns their ids.
fn register(
    store: &mut Store,
    params: &GalleryParams,
    plans: &[EpochPlan],
) -> Result<(Vec<i64>, Vec<Vec<i64>>)> {
    let tx = store.conn.transaction()?;
    let has: i64 = tx.query_row("SELECT count(*) FROM gallery", [], |r| r.get(0))?;
    if has == 0 {
        Store::set_params(&tx, params)?;
    }
    let mut epoch_ids = Vec::new();
    let mut mosaic_ids = Vec::new();
    for p in plans {
        tx.execute(
            "INSERT OR IGNORE INTO epochs(label) VALUES (?1)",
            [&p.label],
        )?;
        let eid: i64 = tx.query_row("SELECT id FROM epochs WHERE label = ?1", [&p.label], |r| {
            r.get(0)
        })?;
        let mut ids = Vec::new();
        for m in &p.mosaics {
            let path = m.path.display().to_string();
            tx.execute(
                "INSERT OR IGNORE INTO mosaics(epoch_id, path, srs, width, height, min_lat, min_lon, max_lat, max_lon)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)",
                params![
                    eid, path, m.srs_name, m.width as i64, m.height as i64,
                    m.bbox.min_lat, m.bbox.min_lon, m.bbox.max_lat, m.bbox.max_lon
                ],
            )?;
            ids.push(tx.query_row(
                "SELECT id FROM mosaics WHERE epoch_id = ?1 AND path = ?2",
                params![eid, path],
                |r| r.get(0),
            )?);
        }
        epoch_ids.push(eid);
        mosaic_ids.push(ids);
    }
    tx.commit()?;
    Ok((epoch_ids, mosaic_ids))
}

/// (scale bits, row, col) of every cell of an epoch already handled.
fn done_cells(store: &Store, epoch_id: i64) -> Result<HashSet<(u64, i64, i64)>> {
    let mut set = HashSet::new();
    for table in ["tiles", "skipped"] {
        let mut st = store.conn.prepare(&format!(
            "SELECT scale, row, col FROM {table} WHERE epoch_id = ?1"
        ))?;
        let rows = st.query_map([epoch_id], |r| {
            Ok((r.get::<_, f64>(0)?.to_bits(), r.get(1)?, r.get(2)?))
        })?;
        for r in rows {
            set.insert(r?);
        }
    }
    Ok(set)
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
    let win = mosaic::warp_window(
        &sources,
        fp.merc,
        params.out_px as usize,
        params.resampling,
        plan.mosaics[0].rgb_bands,
        o.fill_rgb,
    )?;
    let nodata = win.nodata_fraction();
    if nodata > o.max_nodata {
        return Ok(skipped(nodata));
    }
    let image = encode(&win.rgb, win.size as u32, params.format)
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
        format: params.format.name(),
        nodata,
        image,
        bbox: fp.bbox,
        class: None,
    }))
}

/// Encodes RGB pixels (JPEG at quality 90, PNG, or lossless WebP).
pub fn encode(rgb: &[u8], size: u32, format: TileFormat) -> image::ImageResult<Vec<u8>> {
    use image::codecs::{jpeg::JpegEncoder, png::PngEncoder, webp::WebPEncoder};
    use image::{ExtendedColorType, ImageEncoder};
    let mut buf = Cursor::new(Vec::new());
    match format {
        TileFormat::Jpeg => JpegEncoder::new_with_quality(&mut buf, 90).write_image(
            rgb,
            size,
            size,
            ExtendedColorType::Rgb8,
        )?,
        TileFormat::Png => {
            PngEncoder::new(&mut buf).write_image(rgb, size, size, ExtendedColorType::Rgb8)?
        }
        TileFormat::Webp => WebPEncoder::new_lossless(&mut buf).write_image(
            rgb,
            size,
            size,
            ExtendedColorType::Rgb8,
        )?,
    }
    Ok(buf.into_inner())
}
