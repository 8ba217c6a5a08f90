//! The DenseUAV dataset layout: its positions file, its satellite gallery and drone queries,
//! and `skyfix import denseuav`, which turns the pre-cut satellite images into a gallery.
//!
//! Layout (under the dataset root):
//! - `Dense_GPS_ALL.txt`: one line per image, `path E<lon> N<lat> <height>` (longitude first),
//!   `path` relative to the root (`test/query_drone/000001/H80.JPG`).
//! - `test/gallery_satellite/<class>/H80.tif`, `H90.tif`, `H100.tif`: the sampling point's
//!   satellite crops matching the drone heights; `H80_old.tif`, ...: the same crops from the
//!   older epoch.
//! - `test/query_drone/<class>/*.JPG`: the drone photos of the sampling point.
//!
//! A tile's class is its folder name; its scale is `height / 100` (0.8, 0.9, 1.0); its ground
//! width is its pixel width at the resolution of Web Mercator zoom `zoom` (DenseUAV's crops
//! are Google level 20). Positions are looked up by the path's last three components
//! (`gallery_satellite/<class>/<file>`), so a file written with another prefix still matches;
//! an `_old` image without its own line takes the position of its current-epoch twin, and
//! failing that of any image of its class (all images of a class share the sampling point).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::imagery::TileFormat;
use crate::imagery::{centre_square, encode_tile, files_with, open_image, Query};
use crate::interrupt;
use crate::mosaic::Resampling;
use crate::progress::Progress;
use crate::store::writer::{GalleryWriter, NewEpoch, NewMosaic, NewTile, Record};
use crate::store::{GalleryParams, Store};

/// The positions file at the dataset root.
pub const POSITIONS_FILE: &str = "Dense_GPS_ALL.txt";
const GALLERY_DIR: &str = "test/gallery_satellite";
const QUERY_DIR: &str = "test/query_drone";
/// The `source` a gallery imported from DenseUAV records.
pub const SOURCE: &str = "denseuav";

/// A position from the positions file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Position {
    pub lat: f64,
    pub lon: f64,
    pub height_m: f64,
}

/// `Dense_GPS_ALL.txt`, keyed by the last three path components.
#[derive(Debug)]
pub struct Positions {
    pub path: PathBuf,
    by_key: HashMap<String, Position>,
}

/// The last three components of a path, `/`-separated.
fn key(p: &str) -> String {
    let parts: Vec<&str> = p
        .split(['/', '\\'])
        .filter(|s| !s.is_empty() && *s != ".")
        .collect();
    parts[parts.len().saturating_sub(3)..].join("/")
}

impl Positions {
    /// Reads a positions file; a malformed line is an error naming the file and line.
    pub fn load(path: &Path) -> Result<Positions> {
        let text = crate::input::read_text(path, crate::input::TEXT)?;
        let mut by_key = HashMap::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let bad = |why: &str| Error::input(path, format!("line {}: {why}: '{line}'", i + 1));
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() < 3 {
                return Err(bad("expected 'path E<lon> N<lat> <height>'"));
            }
            let coord = |s: &str, prefix: char, max: f64| -> Option<f64> {
                let v: f64 = s.strip_prefix(prefix)?.parse().ok()?;
                (v.is_finite() && v.abs() <= max).then_some(v)
            };
            let lon = coord(f[1], 'E', 180.0).ok_or_else(|| bad("bad longitude E<deg>"))?;
            let lat = coord(f[2], 'N', 90.0).ok_or_else(|| bad("bad latitude N<deg>"))?;
            let height_m = match f.get(3) {
                Some(h) => h.parse().map_err(|_| bad("bad height"))?,
                None => f64::NAN,
            };
            by_key.insert(key(f[0]), Position { lat, lon, height_m });
        }
        if by_key.is_empty() {
            return Err(Error::input(path, "has no positions"));
        }
        Ok(Positions {
            path: path.to_path_buf(),
            by_key,
        })
    }

    /// The position of the file `rel` (a path relative to the dataset root).
    pub fn get(&self, rel: &str) -> Option<Position> {
        self.by_key.get(&key(rel)).copied()
    }

    /// Any position of an image in `dir/<class>/` (`dir` one of the dataset's folders).
    fn any_of_class(&self, dir: &str, class: &str) -> Option<Position> {
        let prefix = format!("{dir}/{class}/");
        self.by_key
            .iter()
            .filter(|(k, _)| k.starts_with(&prefix))
            .min_by(|a, b| a.0.cmp(b.0))
            .map(|(_, p)| *p)
    }
}

/// A satellite image of the dataset's gallery.
#[derive(Debug, Clone)]
pub struct SatImage {
    pub path: PathBuf,
    pub class: String,
    /// Index of the class in name order (the tile's grid row).
    pub class_idx: i64,
    pub height_m: u32,
    pub old: bool,
    pub pos: Position,
    /// The position came from another image of the class.
    pub inherited: bool,
    /// Width and height in pixels (read from the file's header).
    pub dims: (u32, u32),
}

/// Class folders under `dir`, sorted by name.
fn class_dirs(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::input(dir, format!("cannot list: {e}")))?;
    let mut v: Vec<(String, PathBuf)> = rd
        .flatten()
        .filter(|e| e.path().is_dir())
        .map(|e| (e.file_name().to_string_lossy().into_owned(), e.path()))
        .collect();
    v.sort();
    if v.is_empty() {
        return Err(Error::input(dir, "has no class folders"));
    }
    Ok(v)
}

/// `H<height>[_old]` from a satellite file stem.
fn parse_stem(stem: &str) -> Option<(u32, bool)> {
    let (s, old) = match stem.strip_suffix("_old") {
        Some(s) => (s, true),
        None => (stem, false),
    };
    let h: u32 = s.strip_prefix(['H', 'h'])?.parse().ok()?;
    (h > 0).then_some((h, old))
}

fn rel(root: &Path, p: &Path) -> String {
    p.strip_prefix(root)
        .unwrap_or(p)
        .to_string_lossy()
        .replace('\\', "/")
}

/// Every satellite image of the test gallery with its position and pixel size.
pub fn gallery_images(root: &Path, pos: &Positions) -> Result<Vec<SatImage>> {
    let mut out = Vec::new();
    for (ci, (class, dir)) in class_dirs(&root.join(GALLERY_DIR))?.into_iter().enumerate() {
        for f in files_with(&dir, &["tif", "tiff"])? {
            let stem = f.file_stem().unwrap_or_default().to_string_lossy();
            let (height_m, old) = parse_stem(&stem).ok_or_else(|| {
                Error::input(&f, "expected a name H<height>.tif or H<height>_old.tif")
            })?;
            let own = pos.get(&rel(root, &f));
            let twin = || pos.get(&format!("{GALLERY_DIR}/{class}/H{height_m}.tif"));
            let class_pos = || {
                pos.any_of_class("gallery_satellite", &class)
                    .or_else(|| pos.any_of_class("query_drone", &class))
            };
            let (p, inherited) = match own {
                Some(p) => (p, false),
                None => (
                    twin().or_else(class_pos).ok_or_else(|| {
                        Error::input(
                            &f,
                            format!(
                                "has no position in {} (nor does its class)",
                                pos.path.display()
                            ),
                        )
                    })?,
                    true,
                ),
            };
            crate::input::check(&f, crate::input::IMAGE)?;
            let dims = image::image_dimensions(&f)
                .map_err(|e| Error::image(&f, format!("cannot read: {e}")))?;
            out.push(SatImage {
                dims,
                path: f,
                class: class.clone(),
                class_idx: ci as i64,
                height_m,
                old,
                pos: p,
                inherited,
            });
        }
    }
    if out.is_empty() {
        return Err(Error::input(
            root.join(GALLERY_DIR),
            "has no H<height>.tif images",
        ));
    }
    Ok(out)
}

/// The drone queries of the test split, with their positions and classes.
pub fn queries(root: &Path) -> Result<Vec<Query>> {
    let pos = Positions::load(&root.join(POSITIONS_FILE))?;
    let mut out = Vec::new();
    for (class, dir) in class_dirs(&root.join(QUERY_DIR))? {
        for f in files_with(&dir, &["jpg", "jpeg", "png"])? {
            let p = pos.get(&rel(root, &f)).ok_or_else(|| {
                Error::input(&f, format!("has no position in {}", pos.path.display()))
            })?;
            out.push(Query {
                path: f,
                lat: p.lat,
                lon: p.lon,
                class: Some(class.clone()),
            });
        }
    }
    if out.is_empty() {
        return Err(Error::input(root.join(QUERY_DIR), "has no drone photos"));
    }
    Ok(out)
}

/// Options of `skyfix import denseuav`.
#[derive(Debug, Clone)]
pub struct ImportOptions {
    pub root: PathBuf,
    pub db: PathBuf,
    /// Zoom whose resolution the satellite crops have (DenseUAV: Google level 20).
    pub zoom: u8,
    /// Stored tile side in pixels.
    pub out_px: u32,
    pub format: TileFormat,
    /// Epoch labels of the current and the `_old` images.
    pub epoch: String,
    pub old_epoch: String,
}

/// What `skyfix import denseuav --json` prints.
#[derive(Debug, Clone, Serialize)]
pub struct ImportReport {
    pub db: String,
    pub root: String,
    pub classes: usize,
    pub images: usize,
    pub written: usize,
    pub existing: usize,
    /// Images whose position came from another image of their class.
    pub inherited_positions: usize,
    /// Median distance between neighbouring sampling points, metres (the gallery's spacing).
    pub spacing_m: f64,
    pub seconds: f64,
}

/// Median distance from each sampling point to its nearest other one.
fn median_spacing(points: &[(f64, f64)]) -> f64 {
    let mut d: Vec<f64> = points
        .par_iter()
        .map(|a| {
            points
                .iter()
                .filter(|b| *b != a)
                .map(|b| geo::distance_m(a.0, a.1, b.0, b.1))
                .fold(f64::INFINITY, f64::min)
        })
        .filter(|d| d.is_finite())
        .collect();
    if d.is_empty() {
        return 20.0; // one sampling point: DenseUAV's interval
    }
    d.sort_by(f64::total_cmp);
    d[d.len() / 2]
}

fn cut(img: &SatImage, o: &ImportOptions, epoch_id: i64, mosaic_id: i64) -> Result<Record> {
    let rgb = open_image(&img.path)?.to_rgb8();
    let sq = centre_square(&rgb);
    let px = sq.width();
    let small = image::imageops::resize(
        &sq,
        o.out_px,
        o.out_px,
        image::imageops::FilterType::Lanczos3,
    );
    let bytes = encode_tile(small.as_raw(), o.out_px, o.format)
        .map_err(|e| Error::image(&img.path, format!("cannot encode tile: {e}")))?;
    let width_m = f64::from(px) * geo::ground_res(img.pos.lat, o.zoom);
    let (lat, lon) = (img.pos.lat, img.pos.lon);
    let (dy, dx) = (
        width_m / 2.0 / geo::metres_per_deg_lat(lat),
        width_m / 2.0 / geo::metres_per_deg_lon(lat),
    );
    let (x, y) = geo::tile_xyz(lat, lon, o.zoom);
    Ok(Record::Tile(NewTile {
        epoch_id,
        scale: f64::from(img.height_m) / 100.0,
        row: img.class_idx,
        col: 0,
        lat,
        lon,
        width_m,
        z: o.zoom,
        x,
        y,
        mosaic_id,
        px: o.out_px,
        format: o.format,
        nodata: 0.0,
        image: bytes,
        bbox: BBox {
            min_lat: lat - dy,
            min_lon: lon - dx,
            max_lat: lat + dy,
            max_lon: lon + dx,
        },
        class: Some(img.class.clone()),
    }))
}

/// Refuses a gallery built from mosaics, or imported with other parameters.
fn check_existing(store: &Store, o: &ImportOptions) -> Result<()> {
    store.check_source(Some(SOURCE))?;
    if let Some(p) = store.params()? {
        if p.zoom != o.zoom || p.out_px != o.out_px || p.format != o.format {
            return Err(Error::gallery(
                &store.path,
                format!(
                    "was imported with zoom {}, out-px {}, format {}: give the same values",
                    p.zoom, p.out_px, p.format
                ),
            ));
        }
    }
    Ok(())
}

/// The parameters of a gallery imported from `images`: the grid spacing is the median
/// distance between sampling points, the tile size the median crop side at scale 1.
fn import_params(o: &ImportOptions, images: &[SatImage], points: &[(f64, f64)]) -> GalleryParams {
    let mut sizes: Vec<f64> = images
        .iter()
        .filter(|i| !i.old)
        .take(64)
        .map(|img| f64::from(img.dims.0.min(img.dims.1)) * 100.0 / f64::from(img.height_m))
        .collect();
    sizes.sort_by(f64::total_cmp);
    GalleryParams {
        zoom: o.zoom,
        spacing_m: median_spacing(points),
        tile_px: sizes
            .get(sizes.len() / 2)
            .copied()
            .unwrap_or(1.0)
            .round()
            .max(1.0) as u32,
        out_px: o.out_px,
        format: o.format,
        resampling: Resampling::Lanczos,
        origin_lat: points[0].0,
        origin_lon: points[0].1,
    }
}

/// The two epochs (current, old) and each image as a source of its epoch.
fn import_epochs(o: &ImportOptions, images: &[SatImage]) -> Result<Vec<NewEpoch>> {
    let mut epochs = [&o.epoch, &o.old_epoch].map(|label| NewEpoch {
        label: label.clone(),
        mosaics: Vec::new(),
        skip_rule: None,
        map_accuracy_m: None,
    });
    for img in images {
        let (w, h) = img.dims;
        let at = BBox {
            min_lat: img.pos.lat,
            max_lat: img.pos.lat,
            min_lon: img.pos.lon,
            max_lon: img.pos.lon,
        };
        epochs[usize::from(img.old)].mosaics.push(NewMosaic {
            path: std::path::absolute(&img.path)?.display().to_string(),
            srs: String::new(),
            width: u64::from(w),
            height: u64::from(h),
            bbox: at,
        });
    }
    Ok(epochs.into())
}

fn check_options(o: &ImportOptions) -> Result<()> {
    crate::store::params::check_zoom(o.zoom)?;
    crate::store::params::check_out_px(o.out_px)?;
    crate::value::label("epochs", &o.epoch)?;
    crate::value::label("epochs", &o.old_epoch)?;
    if o.epoch.is_empty() || o.old_epoch.is_empty() || o.epoch == o.old_epoch {
        return Err(Error::invalid(
            "epochs",
            format!("{},{}", o.epoch, o.old_epoch),
            "need two distinct labels",
        ));
    }
    if !o.root.is_dir() {
        return Err(Error::input(&o.root, "is not a DenseUAV dataset folder"));
    }
    Ok(())
}

/// Imports the dataset's test gallery into `o.db` (created when absent; a rerun adds only
/// what is missing, so an interrupted import resumes).
pub fn import(o: &ImportOptions, progress: &dyn Progress) -> Result<ImportReport> {
    let t0 = Instant::now();
    check_options(o)?;
    // Everything is read and checked before the database is touched.
    let pos = Positions::load(&o.root.join(POSITIONS_FILE))?;
    let images = gallery_images(&o.root, &pos)?;
    let mut points: Vec<(f64, f64)> = images.iter().map(|i| (i.pos.lat, i.pos.lon)).collect();
    points.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    points.dedup();
    let params = import_params(o, &images, &points);
    params.validate()?;
    let classes: HashSet<&str> = images.iter().map(|i| i.class.as_str()).collect();
    if Store::check(&o.db)? {
        check_existing(&Store::open_read(&o.db)?, o)?;
    }
    let epochs = import_epochs(o, &images)?;
    let (mut writer, ids) = GalleryWriter::open(&o.db, &params, Some(SOURCE), None, &epochs)?;
    let result = write_images(&mut writer, o, &images, &ids, progress);
    let written = match result {
        Ok(n) => {
            writer.finish();
            n
        }
        Err(e) => {
            if !matches!(e, Error::Interrupted) {
                writer.discard();
            }
            return Err(e);
        }
    };
    Ok(ImportReport {
        db: o.db.display().to_string(),
        root: o.root.display().to_string(),
        classes: classes.len(),
        images: images.len(),
        written,
        existing: images.len() - written,
        inherited_positions: images.iter().filter(|i| i.inherited).count(),
        spacing_m: params.spacing_m,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Writes the images not yet in the gallery, 64 per transaction; returns how many this run
/// stored.
fn write_images(
    writer: &mut GalleryWriter,
    o: &ImportOptions,
    images: &[SatImage],
    ids: &crate::store::writer::Registered,
    progress: &dyn Progress,
) -> Result<usize> {
    let epoch_of = |img: &SatImage| ids.epoch_ids[usize::from(img.old)];
    let done: Vec<HashSet<(u64, i64, i64)>> = ids
        .epoch_ids
        .iter()
        .map(|&e| writer.done_cells(e))
        .collect::<Result<_>>()?;
    // Each image's mosaic id: its index among its epoch's images.
    let mut nth = [0usize; 2];
    let mut todo: Vec<(i64, &SatImage)> = Vec::new();
    for img in images {
        let e = usize::from(img.old);
        let mosaic_id = ids.mosaic_ids[e][nth[e]];
        nth[e] += 1;
        let s = (f64::from(img.height_m) / 100.0).to_bits();
        if !done[e].contains(&(s, img.class_idx, 0)) {
            todo.push((mosaic_id, img));
        }
    }
    progress.start(todo.len() as u64);
    let mut written = 0;
    for chunk in todo.chunks(64) {
        interrupt::check()?;
        let batch: Vec<Record> = chunk
            .par_iter()
            .map(|(mosaic_id, img)| cut(img, o, epoch_of(img), *mosaic_id))
            .collect::<Result<_>>()?;
        // Count what this run stored: a concurrent import may have written some first.
        written += writer.write_batch(&batch)?.iter().filter(|s| **s).count();
        progress.advance(chunk.len() as u64);
    }
    progress.finish();
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_the_last_three_components() {
        assert_eq!(
            key("test/query_drone/000001/H80.JPG"),
            "query_drone/000001/H80.JPG"
        );
        assert_eq!(
            key("/data/DenseUAV/test/gallery_satellite/7/H90.tif"),
            "gallery_satellite/7/H90.tif"
        );
        assert_eq!(key(".\\test\\a\\b.tif"), "test/a/b.tif");
    }

    #[test]
    fn stems() {
        assert_eq!(parse_stem("H80"), Some((80, false)));
        assert_eq!(parse_stem("H100_old"), Some((100, true)));
        assert_eq!(parse_stem("H0"), None);
        assert_eq!(parse_stem("sat"), None);
    }

    #[test]
    fn positions_file_longitude_first() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join(POSITIONS_FILE);
        std::fs::write(
            &p,
            "test/query_drone/000001/H80.JPG E120.387 N30.324 80\n\n\
             test/gallery_satellite/000001/H80.tif E120.388 N30.325 80.0\n",
        )
        .unwrap();
        let pos = Positions::load(&p).unwrap();
        let q = pos.get("test/query_drone/000001/H80.JPG").unwrap();
        assert_eq!((q.lat, q.lon, q.height_m), (30.324, 120.387, 80.0));
        std::fs::write(&p, "a/b/c.JPG N30.3 E120.3 80\n").unwrap();
        let e = Positions::load(&p).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("longitude"), "{e}");
    }
}
