//! `skyfix export`: what a flight needs, cut out of a region gallery.
//!
//! - `mbtiles`, `gpkg`, `xyz`: the standard 256 px Web Mercator pyramid of one epoch's
//!   mosaics (see [`pyramid`]) from `--zoom MIN-MAX` (default: build zoom - 4 to build zoom);
//! - `gallery`: a skyfix database with the tiles and embeddings inside the area.
//!
//! Map formats record how accurately the epoch's imagery is georeferenced, as the gallery
//! states it ([`map_accuracy_json`]): MBTiles in the `skyfix_map_accuracy` metadata row,
//! GeoPackage in the tile table's `gpkg_contents.description`.
//!
//! Everything is validated before any output exists; the output is written under a temporary
//! name beside OUT and renamed at the end, so a failure leaves nothing half-written; an
//! existing OUT is replaced only with `--force`.

pub mod area;
pub mod gallery;
pub(crate) mod pyramid;
pub(crate) mod sinks;

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::imagery::TileFormat;
use crate::mosaic::Resampling;
use crate::outfile::TempOut;
use crate::progress::Progress;
use crate::store::containers::{self, Gpkg, MbTiles};
use crate::store::{EpochSummary, GalleryParams, Store, Summary};
use area::Area;
use pyramid::{Counts, Sink};

/// What `export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Mbtiles,
    Gpkg,
    Xyz,
    Gallery,
}

crate::named_enum!(Format {
    Mbtiles => "mbtiles",
    Gpkg => "gpkg",
    Xyz => "xyz",
    Gallery => "gallery",
});

/// Options of an export.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    pub db: PathBuf,
    pub area: Area,
    pub format: Format,
    pub epoch: Option<String>,
    /// (min, max) zoom; None: build zoom - 4 to build zoom.
    pub zooms: Option<(u8, u8)>,
    pub tile_format: TileFormat,
    /// None: the gallery's resampling.
    pub resampling: Option<Resampling>,
    pub attribution: Option<String>,
    pub out: PathBuf,
    pub force: bool,
}

/// Tiles written at one zoom.
#[derive(Debug, Clone, Serialize)]
pub struct ZoomCount {
    pub zoom: u8,
    pub tiles: u64,
}

/// What `skyfix export --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct ExportReport {
    pub out: String,
    pub format: Format,
    /// The epoch drawn (map formats).
    pub epoch: Option<String>,
    pub min_zoom: Option<u8>,
    pub max_zoom: Option<u8>,
    pub tile_format: Option<TileFormat>,
    /// Tiles written (all zooms), or gallery tiles copied.
    pub tiles: u64,
    pub per_zoom: Vec<ZoomCount>,
    /// Gallery format: embeddings copied.
    pub embeddings: Option<u64>,
    /// Gallery format: blocks of refinement features copied (`skyfix features`).
    pub feature_blocks: Option<u64>,
    /// W, S, E, N of what was written, degrees.
    pub bounds: [f64; 4],
    /// Size on disk.
    pub bytes: u64,
    pub seconds: f64,
}

/// Parses `--zoom` as `Z` or `MIN-MAX`.
pub fn parse_zooms(s: &str) -> Result<(u8, u8)> {
    let bad = || {
        Error::invalid(
            "zoom",
            s,
            "expected Z or MIN-MAX with 0 <= MIN <= MAX <= 24",
        )
    };
    let (a, b) = match s.split_once('-') {
        Some((a, b)) => (a.trim(), b.trim()),
        None => (s.trim(), s.trim()),
    };
    let (a, b): (u8, u8) = (a.parse().map_err(|_| bad())?, b.parse().map_err(|_| bad())?);
    if a > b || b > geo::MAX_ZOOM {
        return Err(bad());
    }
    Ok((a, b))
}

fn size_of(p: &Path) -> u64 {
    if p.is_dir() {
        std::fs::read_dir(p)
            .map(|rd| rd.flatten().map(|e| size_of(&e.path())).sum())
            .unwrap_or(0)
    } else {
        std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
    }
}

fn area_text(a: &Area) -> String {
    let b = &a.bbox;
    format!(
        "{:.6},{:.6},{:.6},{:.6}",
        b.min_lon, b.min_lat, b.max_lon, b.max_lat
    )
}

/// The gallery's part inside the area as an onboard gallery at `tmp.tmp`.
fn export_gallery(
    store: &Store,
    o: &ExportOptions,
    footprint: BBox,
    t0: Instant,
) -> Result<ExportReport> {
    let tmp = TempOut::new(&o.out, o.force)?;
    let c = gallery::copy(store, &o.area, &tmp.tmp).map_err(|e| naming_output(e, &o.out))?;
    let bounds = Store::open_read(&tmp.tmp)?
        .footprint()?
        .unwrap_or(footprint);
    tmp.commit()?;
    Ok(gallery_report(o, c, bounds, t0))
}

/// The report of an onboard gallery written to `o.out`.
fn gallery_report(
    o: &ExportOptions,
    c: gallery::Copied,
    bounds: BBox,
    t0: Instant,
) -> ExportReport {
    ExportReport {
        out: o.out.display().to_string(),
        format: o.format,
        epoch: None,
        min_zoom: None,
        max_zoom: None,
        tile_format: None,
        tiles: c.tiles,
        per_zoom: Vec::new(),
        embeddings: Some(c.embeddings),
        feature_blocks: Some(c.feature_blocks),
        bounds: bounds.wsen(),
        bytes: size_of(&o.out),
        seconds: t0.elapsed().as_secs_f64(),
    }
}

/// The catalog's region inside the area, assembled from its shards as one onboard gallery.
fn export_catalog_gallery(o: &ExportOptions, t0: Instant) -> Result<ExportReport> {
    crate::outfile::distinct(&[("out", &o.out)], &[("db", &o.db)])?;
    let tmp = TempOut::new(&o.out, o.force)?;
    let c =
        gallery::from_catalog(&o.db, &o.area, &tmp.tmp).map_err(|e| naming_output(e, &o.out))?;
    let bounds = Store::open_read(&tmp.tmp)?
        .footprint()?
        .expect("a gallery with tiles has a footprint");
    tmp.commit()?;
    Ok(gallery_report(o, c, bounds, t0))
}

/// `{"EPOCH": {"ce95_m": M, "stated": true}}` for each epoch (`"ce95_m": null, "stated":
/// false` where the gallery does not state it): how accurately its imagery is georeferenced,
/// the radius holding 95% of position errors, metres.
pub fn map_accuracy_json(epochs: &[&EpochSummary]) -> String {
    let map: serde_json::Map<String, serde_json::Value> = epochs
        .iter()
        .map(|e| {
            let v = serde_json::json!({
                "ce95_m": e.map_accuracy_m,
                "stated": e.map_accuracy_m.is_some(),
            });
            (e.epoch.clone(), v)
        })
        .collect();
    serde_json::Value::Object(map).to_string()
}

/// The epoch whose mosaics map formats draw: `--epoch`, or the only one.
fn pick_epoch<'a>(summary: &'a Summary, o: &ExportOptions) -> Result<&'a EpochSummary> {
    let labels: Vec<&str> = summary.epochs.iter().map(|e| e.epoch.as_str()).collect();
    match &o.epoch {
        Some(e) => summary
            .epochs
            .iter()
            .find(|x| &x.epoch == e)
            .ok_or_else(|| {
                Error::invalid("epoch", e, format!("the gallery has {}", labels.join(", ")))
            }),
        None if summary.epochs.len() == 1 => Ok(&summary.epochs[0]),
        None => Err(Error::MissingValue {
            what: "epoch",
            why: format!(
                "the gallery has epochs {} and a map export draws one",
                labels.join(", ")
            ),
        }),
    }
}

/// The epoch's mosaics as pyramid sources; each must be georeferenced and still in place.
fn map_sources(store: &Store, epoch: &EpochSummary) -> Result<Vec<pyramid::Source>> {
    let mut sources = Vec::new();
    for m in &epoch.mosaics {
        let p = PathBuf::from(&m.path);
        if !m.is_georeferenced() {
            return Err(Error::gallery(
                &store.path,
                format!(
                    "epoch {} was imported from pre-cut images, not mosaics: only --format gallery can export it",
                    epoch.epoch
                ),
            ));
        }
        if !p.exists() {
            return Err(Error::mosaic(
                &p,
                format!(
                    "is no longer at its path (epoch {}): map tiles are drawn from the mosaics (restore it, or export --format gallery, which needs only the database)",
                    epoch.epoch
                ),
            ));
        }
        sources.push(pyramid::source(&p)?);
    }
    Ok(sources)
}

/// The area inside the mosaics' (Web Mercator) extent.
fn covered(sources: &[pyramid::Source], area: &Area) -> BBox {
    let ext = sources.iter().fold(
        [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ],
        |a, s| {
            [
                a[0].min(s.merc[0]),
                a[1].min(s.merc[1]),
                a[2].max(s.merc[2]),
                a[3].max(s.merc[3]),
            ]
        },
    );
    let (s_lat, w_lon) = geo::from_mercator(ext[0], ext[1]);
    let (n_lat, e_lon) = geo::from_mercator(ext[2], ext[3]);
    BBox {
        min_lon: w_lon.max(area.bbox.min_lon),
        min_lat: s_lat.max(area.bbox.min_lat),
        max_lon: e_lon.min(area.bbox.max_lon),
        max_lat: n_lat.min(area.bbox.max_lat),
    }
}

/// What a map export writes: the sources, tile levels and what the tiles cover.
struct MapPlan<'a> {
    store: &'a Store,
    epoch: &'a EpochSummary,
    sources: Vec<pyramid::Source>,
    levels: pyramid::Levels,
    zooms: (u8, u8),
    bounds: BBox,
    resampling: Resampling,
    /// The output's file stem, for the container's name.
    name: String,
}

impl MapPlan<'_> {
    fn pyramid(&self, o: &ExportOptions, sink: &mut dyn Sink, p: &dyn Progress) -> Result<Counts> {
        pyramid::build(
            &self.sources,
            &self.levels,
            o.tile_format,
            self.resampling,
            sink,
            p,
        )
    }

    fn mbtiles(&self, o: &ExportOptions, tmp: &Path, p: &dyn Progress) -> Result<Counts> {
        let mut s = MbTiles::create(tmp)?;
        let counts = self.pyramid(o, &mut s, p)?;
        let b = &self.bounds;
        let (zmin, zmax) = self.zooms;
        let (clat, clon) = ((b.min_lat + b.max_lat) / 2.0, (b.min_lon + b.max_lon) / 2.0);
        let mut meta: Vec<(&str, String)> = vec![
            ("name", format!("{} ({})", self.name, self.epoch.epoch)),
            ("format", o.tile_format.extension().into()),
            ("bounds", b.wsen().map(|v| format!("{v:.8}")).join(",")),
            (
                "center",
                format!("{clon:.8},{clat:.8},{}", (zmin + zmax) / 2),
            ),
            ("minzoom", zmin.to_string()),
            ("maxzoom", zmax.to_string()),
            ("type", "baselayer".into()),
            ("skyfix_map_accuracy", map_accuracy_json(&[self.epoch])),
            ("version", "1".into()),
            (
                "description",
                format!(
                    "skyfix export of {} epoch {}",
                    self.store.path.display(),
                    self.epoch.epoch
                ),
            ),
        ];
        let attribution = o
            .attribution
            .clone()
            .or_else(|| self.sources.iter().find_map(|s| s.copyright.clone()));
        if let Some(a) = attribution {
            meta.push(("attribution", a));
        }
        s.finish(&meta)?;
        Ok(counts)
    }

    fn gpkg(&self, o: &ExportOptions, tmp: &Path, p: &dyn Progress) -> Result<Counts> {
        let mut s = Gpkg::create(tmp, &containers::table_name(&self.name))?;
        let counts = self.pyramid(o, &mut s, p)?;
        let b = &self.bounds;
        let (x0, y0) = geo::to_mercator(b.min_lat, b.min_lon);
        let (x1, y1) = geo::to_mercator(b.max_lat, b.max_lon);
        let zooms: Vec<u8> = (self.zooms.0..=self.zooms.1).collect();
        s.finish(
            &format!("{} ({})", self.name, self.epoch.epoch),
            &map_accuracy_json(&[self.epoch]),
            [x0, y0, x1, y1],
            &zooms,
            pyramid::TILE_PX,
        )?;
        Ok(counts)
    }
}

/// Refuses zoom levels that put more than [`pyramid::MAX_TILES`] tiles into the area,
/// before any tile is listed.
fn check_tile_count(sources: &[pyramid::Source], area: &Area, zooms: (u8, u8)) -> Result<()> {
    let n = pyramid::count_bound(sources, area, zooms.0, zooms.1);
    if n > pyramid::MAX_TILES {
        return Err(Error::invalid(
            "zoom",
            format!("{}-{}", zooms.0, zooms.1),
            format!(
                "puts up to {n} tiles into the area, more than the {} one export writes (use fewer zoom levels or a smaller area)",
                pyramid::MAX_TILES
            ),
        ));
    }
    Ok(())
}

/// The map formats: one epoch's mosaics as a Web Mercator pyramid.
fn export_map(
    store: &Store,
    summary: &Summary,
    params: &GalleryParams,
    o: &ExportOptions,
    progress: &dyn Progress,
    t0: Instant,
) -> Result<ExportReport> {
    let epoch = pick_epoch(summary, o)?;
    let zooms = o
        .zooms
        .unwrap_or((params.zoom.saturating_sub(4), params.zoom));
    let sources = map_sources(store, epoch)?;
    check_tile_count(&sources, &o.area, zooms)?;
    let bounds = covered(&sources, &o.area);
    let levels = pyramid::levels(&sources, &o.area, zooms.0, zooms.1);
    if levels[0].1.is_empty()
        || bounds.min_lon >= bounds.max_lon
        || bounds.min_lat >= bounds.max_lat
    {
        return Err(Error::invalid(
            "area",
            area_text(&o.area),
            format!("does not overlap the mosaics of epoch {}", epoch.epoch),
        ));
    }
    let plan = MapPlan {
        store,
        epoch,
        sources,
        levels,
        zooms,
        bounds,
        resampling: o.resampling.unwrap_or(params.resampling),
        name: o
            .out
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "skyfix".into()),
    };
    let tmp = TempOut::new(&o.out, o.force)?;
    let counts = match o.format {
        Format::Mbtiles => plan.mbtiles(o, &tmp.tmp, progress),
        Format::Gpkg => plan.gpkg(o, &tmp.tmp, progress),
        Format::Xyz => sinks::Xyz::create(&tmp.tmp, o.tile_format)
            .and_then(|mut sink| plan.pyramid(o, &mut sink, progress)),
        Format::Gallery => unreachable!("handled by export_gallery"),
    }
    .map_err(|e| naming_output(e, &o.out))?;
    tmp.commit()?;
    Ok(ExportReport {
        out: o.out.display().to_string(),
        format: o.format,
        epoch: Some(epoch.epoch.clone()),
        min_zoom: Some(zooms.0),
        max_zoom: Some(zooms.1),
        tile_format: Some(o.tile_format),
        tiles: counts.iter().map(|c| c.1).sum(),
        per_zoom: counts
            .iter()
            .rev()
            .map(|&(zoom, tiles)| ZoomCount { zoom, tiles })
            .collect(),
        embeddings: None,
        feature_blocks: None,
        bounds: bounds.wsen(),
        bytes: size_of(&o.out),
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// An SQLite error while the output is written (a full disk) names the output, not the
/// gallery read.
fn naming_output(e: Error, out: &Path) -> Error {
    match e {
        Error::Sqlite(s) => Error::Output {
            path: out.to_path_buf(),
            why: format!("cannot write: {s}"),
        },
        e => e,
    }
}

/// Runs an export.
pub fn export(o: &ExportOptions, progress: &dyn Progress) -> Result<ExportReport> {
    let t0 = Instant::now();
    if o.format == Format::Gallery && crate::catalog::is_catalog(&o.db) {
        return export_catalog_gallery(o, t0);
    }
    let store = Store::open_read(&o.db)?;
    crate::outfile::distinct(&[("out", &o.out)], &[("db", &o.db)])?;
    let summary = store.summary()?;
    let no_tiles = || Error::gallery(&store.path, "has no tiles (build it first)");
    let params = summary.params.ok_or_else(no_tiles)?;
    let footprint = summary.footprint_bbox.ok_or_else(no_tiles)?;
    if !o.area.intersects(&footprint) {
        return Err(Error::invalid(
            "area",
            area_text(&o.area),
            format!(
                "does not overlap the gallery (W,S,E,N {:.6},{:.6},{:.6},{:.6})",
                footprint.min_lon, footprint.min_lat, footprint.max_lon, footprint.max_lat
            ),
        ));
    }
    if o.format == Format::Gallery {
        return export_gallery(&store, o, footprint, t0);
    }
    export_map(&store, &summary, &params, o, progress, t0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zoom_ranges() {
        assert_eq!(parse_zooms("16-20").unwrap(), (16, 20));
        assert_eq!(parse_zooms("18").unwrap(), (18, 18));
        for bad in ["20-16", "a", "1-25", "-3"] {
            assert!(parse_zooms(bad).is_err(), "{bad}");
        }
    }
}
