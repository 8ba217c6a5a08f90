//! `skyfix export`: what a flight needs, cut out of a region gallery.
//!
//! - `mbtiles`, `gpkg`, `xyz`: the standard 256 px Web Mercator pyramid of one epoch's
//!   mosaics (see [`pyramid`]) from `--zoom MIN-MAX` (default: build zoom - 4 to build zoom);
//! - `gallery`: a skyfix database with the tiles and embeddings inside the area.
//!
//! Everything is validated before any output exists; the output is written under a temporary
//! name beside OUT and renamed at the end, so a failure leaves nothing half-written; an
//! existing OUT is replaced only with `--force`.

pub mod area;
pub mod gallery;
pub mod pyramid;
pub mod sinks;

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::error::{Error, Result};
use crate::geo;
use crate::mosaic::Resampling;
use crate::outfile::TempOut;
use crate::store::{Store, TileFormat};
use area::Area;
use pyramid::Sink;

/// What `export` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    Mbtiles,
    Gpkg,
    Xyz,
    Gallery,
}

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

fn same_file(a: &Path, b: &Path) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Runs an export.
pub fn export(o: &ExportOptions, progress: &indicatif::ProgressBar) -> Result<ExportReport> {
    let t0 = Instant::now();
    let store = Store::open_read(&o.db)?;
    if same_file(&o.db, &o.out) {
        return Err(Error::Output {
            path: o.out.clone(),
            why: "is the gallery being exported".into(),
        });
    }
    let summary = store.summary()?;
    let params = summary
        .params
        .ok_or_else(|| Error::gallery(&store.path, "has no tiles (build it first)"))?;
    let footprint = summary
        .footprint_bbox
        .ok_or_else(|| Error::gallery(&store.path, "has no tiles (build it first)"))?;
    if !o.area.intersects(&footprint) {
        return Err(Error::invalid(
            "area",
            format!(
                "{:.6},{:.6},{:.6},{:.6}",
                o.area.bbox.min_lon, o.area.bbox.min_lat, o.area.bbox.max_lon, o.area.bbox.max_lat
            ),
            format!(
                "does not overlap the gallery (W,S,E,N {:.6},{:.6},{:.6},{:.6})",
                footprint.min_lon, footprint.min_lat, footprint.max_lon, footprint.max_lat
            ),
        ));
    }
    if o.format == Format::Gallery {
        let tmp = TempOut::new(&o.out, o.force)?;
        let c = gallery::copy(&store, &o.area, &tmp.tmp)?;
        let bounds = {
            let s = Store::open_read(&tmp.tmp)?.summary()?;
            s.footprint_bbox.unwrap_or(footprint)
        };
        tmp.commit()?;
        return Ok(ExportReport {
            out: o.out.display().to_string(),
            format: o.format,
            epoch: None,
            min_zoom: None,
            max_zoom: None,
            tile_format: None,
            tiles: c.tiles,
            per_zoom: Vec::new(),
            embeddings: Some(c.embeddings),
            bounds: [
                bounds.min_lon,
                bounds.min_lat,
                bounds.max_lon,
                bounds.max_lat,
            ],
            bytes: size_of(&o.out),
            seconds: t0.elapsed().as_secs_f64(),
        });
    }
    // Map tiles: one epoch's mosaics.
    let labels: Vec<&str> = summary.epochs.iter().map(|e| e.epoch.as_str()).collect();
    let epoch = match &o.epoch {
        Some(e) => summary
            .epochs
            .iter()
            .find(|x| &x.epoch == e)
            .ok_or_else(|| {
                Error::invalid("epoch", e, format!("the gallery has {}", labels.join(", ")))
            })?,
        None if summary.epochs.len() == 1 => &summary.epochs[0],
        None => {
            return Err(Error::invalid(
                "epoch",
                "(none)",
                format!(
                    "the gallery has epochs {}: choose one with --epoch",
                    labels.join(", ")
                ),
            ))
        }
    };
    let (zmin, zmax) = o
        .zooms
        .unwrap_or((params.zoom.saturating_sub(4), params.zoom));
    let mut sources = Vec::new();
    for m in &epoch.mosaics {
        let p = PathBuf::from(&m.path);
        if m.srs.is_empty() {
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
    // What the export covers: the area inside the mosaics' extent.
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
    let bounds = [
        w_lon.max(o.area.bbox.min_lon),
        s_lat.max(o.area.bbox.min_lat),
        e_lon.min(o.area.bbox.max_lon),
        n_lat.min(o.area.bbox.max_lat),
    ];
    let levels = pyramid::levels(&sources, &o.area, zmin, zmax);
    if levels[0].1.is_empty() || bounds[0] >= bounds[2] || bounds[1] >= bounds[3] {
        return Err(Error::invalid(
            "area",
            format!(
                "{:.6},{:.6},{:.6},{:.6}",
                o.area.bbox.min_lon, o.area.bbox.min_lat, o.area.bbox.max_lon, o.area.bbox.max_lat
            ),
            format!("does not overlap the mosaics of epoch {}", epoch.epoch),
        ));
    }
    let tmp = TempOut::new(&o.out, o.force)?;
    let resampling = o.resampling.unwrap_or(params.resampling);
    let name = o
        .out
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "skyfix".into());
    let build = |sink: &mut dyn Sink| {
        pyramid::build(&sources, &levels, o.tile_format, resampling, sink, progress)
    };
    let counts = match o.format {
        Format::Mbtiles => {
            let mut s = sinks::MbTiles::create(&tmp.tmp)?;
            let counts = build(&mut s)?;
            let fmt = match o.tile_format {
                TileFormat::Jpeg => "jpg",
                TileFormat::Png => "png",
                TileFormat::Webp => "webp",
            };
            let (clat, clon) = ((bounds[1] + bounds[3]) / 2.0, (bounds[0] + bounds[2]) / 2.0);
            let mut meta: Vec<(&str, String)> = vec![
                ("name", format!("{name} ({})", epoch.epoch)),
                ("format", fmt.into()),
                ("bounds", bounds.map(|v| format!("{v:.8}")).join(",")),
                (
                    "center",
                    format!("{clon:.8},{clat:.8},{}", (zmin + zmax) / 2),
                ),
                ("minzoom", zmin.to_string()),
                ("maxzoom", zmax.to_string()),
                ("type", "baselayer".into()),
                ("version", "1".into()),
                (
                    "description",
                    format!(
                        "skyfix export of {} epoch {}",
                        store.path.display(),
                        epoch.epoch
                    ),
                ),
            ];
            let attribution = o
                .attribution
                .clone()
                .or_else(|| sources.iter().find_map(|s| s.copyright.clone()));
            if let Some(a) = attribution {
                meta.push(("attribution", a));
            }
            s.finish(&meta)?;
            counts
        }
        Format::Gpkg => {
            let mut s = sinks::Gpkg::create(&tmp.tmp, &sinks::table_name(&name))?;
            let counts = build(&mut s)?;
            let (x0, y0) = geo::to_mercator(bounds[1], bounds[0]);
            let (x1, y1) = geo::to_mercator(bounds[3], bounds[2]);
            let zooms: Vec<u8> = (zmin..=zmax).collect();
            s.finish(
                &format!("{name} ({})", epoch.epoch),
                [x0, y0, x1, y1],
                &zooms,
            )?;
            counts
        }
        Format::Xyz => {
            let mut s = sinks::Xyz::create(&tmp.tmp, o.tile_format)?;
            build(&mut s)?
        }
        Format::Gallery => unreachable!("handled above"),
    };
    tmp.commit()?;
    Ok(ExportReport {
        out: o.out.display().to_string(),
        format: o.format,
        epoch: Some(epoch.epoch.clone()),
        min_zoom: Some(zmin),
        max_zoom: Some(zmax),
        tile_format: Some(o.tile_format),
        tiles: counts.iter().map(|c| c.1).sum(),
        per_zoom: counts
            .iter()
            .rev()
            .map(|&(zoom, tiles)| ZoomCount { zoom, tiles })
            .collect(),
        embeddings: None,
        bounds,
        bytes: size_of(&o.out),
        seconds: t0.elapsed().as_secs_f64(),
    })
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
