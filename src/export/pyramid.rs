//! The Web Mercator tile pyramid of an epoch's mosaics, made the way `gdal2tiles.py --xyz`
//! makes it so both give the same tile set:
//!
//! - a mosaic's extent in EPSG:3857 is that of GDAL's automatically created warped VRT
//!   (`GDALAutoCreateWarpedVRT`, what gdal2tiles reads), and its tiles at zoom `z` are
//!   `ceil(p / 256) - 1` of the extent's pixel coordinates `p` at that zoom, clipped to
//!   the world (gdal2tiles' `MetersToTile`);
//! - base tiles (the highest zoom) are warped from the mosaics with GDAL's warper at 256 px,
//!   RGBA (alpha = valid source pixels);
//! - each lower zoom is built from its four children already written, averaged 2x2 with
//!   alpha weighting, so memory stays at one chunk of tiles whatever the area.
//!
//! Tiles are kept when they intersect the export area.

use std::ffi::CString;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::{Rgba, RgbaImage};
use rayon::prelude::*;

use super::area::Area;
use crate::error::{Error, Result};
use crate::geo::{self, BBox};
use crate::imagery::TileFormat;
use crate::interrupt;
use crate::mosaic::{self, Resampling};
use crate::progress::Progress;

pub const TILE_PX: u32 = 256;
const CHUNK: usize = 64;

/// A mosaic and its warped extent in EPSG:3857.
#[derive(Debug, Clone)]
pub struct Source {
    pub path: PathBuf,
    pub rgb_bands: [usize; 3],
    /// min_x, min_y, max_x, max_y.
    pub merc: [f64; 4],
    /// TIFFTAG_COPYRIGHT (or a COPYRIGHT item) of the file, if any.
    pub copyright: Option<String>,
}

/// Opens a mosaic and computes its extent as gdal2tiles does.
pub fn source(path: &Path) -> Result<Source> {
    let info = mosaic::inspect(path, None)?;
    let ds = gdal::Dataset::open(path).map_err(|e| Error::mosaic(path, e.to_string()))?;
    use gdal::Metadata;
    let copyright = ["TIFFTAG_COPYRIGHT", "COPYRIGHT"]
        .iter()
        .find_map(|k| ds.metadata_item(k, ""))
        .filter(|s| !s.trim().is_empty());
    let dst = gdal::spatial_ref::SpatialRef::from_epsg(3857)?.to_wkt()?;
    let dst = CString::new(dst).expect("WKT has no NUL");
    // SAFETY: `ds` is an open dataset; the returned VRT handle is owned by the Dataset
    // wrapper (closed on drop) and references `ds`, which outlives it in this scope.
    let vrt = unsafe {
        let h = gdal_sys::GDALAutoCreateWarpedVRT(
            ds.c_dataset(),
            std::ptr::null(),
            dst.as_ptr(),
            gdal_sys::GDALResampleAlg::GRA_NearestNeighbour,
            0.0,
            std::ptr::null(),
        );
        if h.is_null() {
            return Err(Error::mosaic(path, "cannot be warped to EPSG:3857"));
        }
        gdal::Dataset::from_c_dataset(h)
    };
    let gt = vrt.geo_transform()?;
    let (w, h) = vrt.raster_size();
    drop(vrt);
    Ok(Source {
        path: info.path,
        rgb_bands: info.rgb_bands,
        // As gdal2tiles: square pixels of gt[1].
        merc: [
            gt[0],
            gt[3] - h as f64 * gt[1],
            gt[0] + w as f64 * gt[1],
            gt[3],
        ],
        copyright,
    })
}

/// XYZ tile range (min_x, min_y, max_x, max_y; y from the north) covering `merc` at `z`.
pub fn tile_range(merc: [f64; 4], z: u8) -> (u32, u32, u32, u32) {
    let half = std::f64::consts::PI * geo::EARTH_RADIUS_M;
    let res = geo::mercator_res(z);
    let last = (1i64 << z) - 1;
    let t = |m: f64| {
        let p = (m + half) / res;
        ((p / f64::from(TILE_PX)).ceil() as i64 - 1).clamp(0, last)
    };
    let (tminx, tmaxx) = (t(merc[0]), t(merc[2]));
    // TMS rows count from the south; XYZ rows from the north.
    let (tminy, tmaxy) = (t(merc[1]), t(merc[3]));
    (
        tminx as u32,
        (last - tmaxy) as u32,
        tmaxx as u32,
        (last - tminy) as u32,
    )
}

/// WGS84 box of tile (z, x, y).
pub fn tile_bbox(z: u8, x: u32, y: u32) -> BBox {
    let b = geo::tile_bounds(z, x, y);
    let (min_lat, min_lon) = geo::from_mercator(b[0], b[1]);
    let (max_lat, max_lon) = geo::from_mercator(b[2], b[3]);
    BBox {
        min_lat,
        min_lon,
        max_lat,
        max_lon,
    }
}

/// The tiles of zoom `z` inside some source's range and touching the area, row by row.
pub fn tiles_at(sources: &[Source], area: &Area, z: u8) -> Vec<(u32, u32)> {
    let mut v: Vec<(u32, u32)> = Vec::new();
    for s in sources {
        let (x0, y0, x1, y1) = tile_range(s.merc, z);
        // Only the part of the range under the area's box.
        let (ax0, ay0) = geo::tile_xyz(area.bbox.max_lat, area.bbox.min_lon, z);
        let (ax1, ay1) = geo::tile_xyz(area.bbox.min_lat, area.bbox.max_lon, z);
        for y in y0.max(ay0)..=y1.min(ay1) {
            for x in x0.max(ax0)..=x1.min(ax1) {
                if area.intersects(&tile_bbox(z, x, y)) {
                    v.push((y, x));
                }
            }
        }
    }
    v.sort_unstable();
    v.dedup();
    v.into_iter().map(|(y, x)| (x, y)).collect()
}

/// Where tiles go: an MBTiles file, a GeoPackage, an XYZ folder.
pub trait Sink {
    fn put(&mut self, z: u8, x: u32, y: u32, data: &[u8]) -> Result<()>;
    fn get(&mut self, z: u8, x: u32, y: u32) -> Result<Option<Vec<u8>>>;
}

/// Encodes an RGBA tile (JPEG drops the alpha).
pub fn encode(img: &RgbaImage, f: TileFormat) -> image::ImageResult<Vec<u8>> {
    use image::codecs::{jpeg::JpegEncoder, png::PngEncoder, webp::WebPEncoder};
    use image::{ExtendedColorType, ImageEncoder};
    let mut buf = Cursor::new(Vec::new());
    let (w, h) = img.dimensions();
    match f {
        TileFormat::Png => {
            PngEncoder::new(&mut buf).write_image(img.as_raw(), w, h, ExtendedColorType::Rgba8)?
        }
        TileFormat::Webp => WebPEncoder::new_lossless(&mut buf).write_image(
            img.as_raw(),
            w,
            h,
            ExtendedColorType::Rgba8,
        )?,
        TileFormat::Jpeg => {
            let rgb = image::DynamicImage::ImageRgba8(img.clone()).to_rgb8();
            JpegEncoder::new_with_quality(&mut buf, 90).write_image(
                rgb.as_raw(),
                w,
                h,
                ExtendedColorType::Rgb8,
            )?
        }
    }
    Ok(buf.into_inner())
}

/// Cuts base tile (z, x, y) from the sources that overlap it; None when none does.
fn base_tile(
    sources: &[Source],
    z: u8,
    x: u32,
    y: u32,
    resampling: Resampling,
) -> Result<Option<RgbaImage>> {
    let b = geo::tile_bounds(z, x, y);
    let over: Vec<PathBuf> = sources
        .iter()
        .filter(|s| s.merc[0] < b[2] && s.merc[2] > b[0] && s.merc[1] < b[3] && s.merc[3] > b[1])
        .map(|s| s.path.clone())
        .collect();
    if over.is_empty() {
        return Ok(None);
    }
    let w = mosaic::warp_window(
        &over,
        b,
        TILE_PX as usize,
        resampling,
        sources[0].rgb_bands,
        None,
        1, // tiles are cut in parallel, one thread each
    )?;
    let mut img = RgbaImage::new(TILE_PX, TILE_PX);
    for (i, p) in img.pixels_mut().enumerate() {
        *p = if w.valid[i] {
            Rgba([w.rgb[3 * i], w.rgb[3 * i + 1], w.rgb[3 * i + 2], 255])
        } else {
            Rgba([0, 0, 0, 0])
        };
    }
    Ok(Some(img))
}

/// A parent tile from its four children (row-major: NW, NE, SW, SE), alpha-weighted 2x2
/// means; None when no child exists.
pub fn overview(children: [Option<RgbaImage>; 4]) -> Option<RgbaImage> {
    if children.iter().all(|c| c.is_none()) {
        return None;
    }
    let half = TILE_PX / 2;
    let mut out = RgbaImage::new(TILE_PX, TILE_PX);
    for (q, c) in children.iter().enumerate() {
        let Some(c) = c else { continue };
        let (ox, oy) = ((q as u32 % 2) * half, (q as u32 / 2) * half);
        for y in 0..half {
            for x in 0..half {
                let (mut acc, mut a) = ([0u32; 3], 0u32);
                for (dx, dy) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let p = c.get_pixel(2 * x + dx, 2 * y + dy).0;
                    let w = u32::from(p[3]);
                    for k in 0..3 {
                        acc[k] += u32::from(p[k]) * w;
                    }
                    a += w;
                }
                let mean = |v: u32| v.checked_add(a / 2).and_then(|n| n.checked_div(a));
                let px = match (mean(acc[0]), mean(acc[1]), mean(acc[2])) {
                    (Some(r), Some(g), Some(b)) => {
                        Rgba([r as u8, g as u8, b as u8, ((a + 2) / 4) as u8])
                    }
                    _ => Rgba([0, 0, 0, 0]),
                };
                out.put_pixel(ox + x, oy + y, px);
            }
        }
    }
    Some(out)
}

fn decode(bytes: &[u8]) -> Result<RgbaImage> {
    Ok(image::load_from_memory(bytes)
        .map_err(|e| Error::Failed(format!("cannot decode a written tile: {e}")))?
        .to_rgba8())
}

/// Tiles written per zoom, highest zoom first.
pub type Counts = Vec<(u8, u64)>;

/// The tiles of each zoom `zmax` down to `zmin` (highest first), as [`tiles_at`].
pub type Levels = Vec<(u8, Vec<(u32, u32)>)>;

/// Most tiles one export writes (all zooms): more is refused before any is listed.
pub const MAX_TILES: u64 = 50_000_000;

/// An upper bound of the tiles of zooms `zmin..=zmax` (each source's tile range under the
/// area's box), from the ranges alone: nothing is listed.
pub fn count_bound(sources: &[Source], area: &Area, zmin: u8, zmax: u8) -> u64 {
    let mut n = 0u64;
    for z in zmin..=zmax {
        let (ax0, ay0) = geo::tile_xyz(area.bbox.max_lat, area.bbox.min_lon, z);
        let (ax1, ay1) = geo::tile_xyz(area.bbox.min_lat, area.bbox.max_lon, z);
        for s in sources {
            let (x0, y0, x1, y1) = tile_range(s.merc, z);
            let w = u64::from(x1.min(ax1)).saturating_sub(u64::from(x0.max(ax0))) + 1;
            let h = u64::from(y1.min(ay1)).saturating_sub(u64::from(y0.max(ay0))) + 1;
            n = n.saturating_add(w * h);
        }
    }
    n
}

pub fn levels(sources: &[Source], area: &Area, zmin: u8, zmax: u8) -> Levels {
    (zmin..=zmax)
        .rev()
        .map(|z| (z, tiles_at(sources, area, z)))
        .collect()
}

/// Encodes a made tile, naming the failure.
fn encoded(img: &RgbaImage, format: TileFormat) -> Result<Vec<u8>> {
    encode(img, format).map_err(|e| Error::Failed(format!("cannot encode a tile: {e}")))
}

/// The tiles of one chunk of the highest zoom, warped from the mosaics (None: no data).
fn base_chunk(
    sources: &[Source],
    z: u8,
    chunk: &[(u32, u32)],
    format: TileFormat,
    resampling: Resampling,
) -> Result<Vec<Option<Vec<u8>>>> {
    chunk
        .par_iter()
        .map(|&(x, y)| {
            base_tile(sources, z, x, y, resampling)?
                .map(|i| encoded(&i, format))
                .transpose()
        })
        .collect()
}

/// The tiles of one chunk of a lower zoom, averaged from their children in `sink`.
fn overview_chunk(
    sink: &mut dyn Sink,
    z: u8,
    chunk: &[(u32, u32)],
    format: TileFormat,
) -> Result<Vec<Option<Vec<u8>>>> {
    let mut kids = Vec::with_capacity(chunk.len());
    for &(x, y) in chunk {
        let mut k: [Option<Vec<u8>>; 4] = Default::default();
        for (q, slot) in k.iter_mut().enumerate() {
            let (cx, cy) = (2 * x + q as u32 % 2, 2 * y + q as u32 / 2);
            *slot = sink.get(z + 1, cx, cy)?;
        }
        kids.push(k);
    }
    kids.into_par_iter()
        .map(|k| {
            let [a, b, c, d] = k.map(|b| b.map(|b| decode(&b)).transpose());
            overview([a?, b?, c?, d?])
                .map(|i| encoded(&i, format))
                .transpose()
        })
        .collect()
}

/// Writes the pyramid of `levels` (from [`levels`]) into `sink`. An interruption stops at
/// the next chunk boundary.
pub fn build(
    sources: &[Source],
    levels: &Levels,
    format: TileFormat,
    resampling: Resampling,
    sink: &mut dyn Sink,
    progress: &dyn Progress,
) -> Result<Counts> {
    let zmax = levels.first().map_or(0, |l| l.0);
    progress.start(levels.iter().map(|l| l.1.len() as u64).sum());
    let mut counts = Vec::new();
    let result = (|| -> Result<()> {
        for (z, tiles) in levels {
            let z = *z;
            let mut n = 0u64;
            for chunk in tiles.chunks(CHUNK) {
                interrupt::check()?;
                let made = if z == zmax {
                    base_chunk(sources, z, chunk, format, resampling)?
                } else {
                    overview_chunk(sink, z, chunk, format)?
                };
                for (&(x, y), t) in chunk.iter().zip(made) {
                    if let Some(t) = t {
                        sink.put(z, x, y, &t)?;
                        n += 1;
                    }
                }
                progress.advance(chunk.len() as u64);
            }
            counts.push((z, n));
        }
        Ok(())
    })();
    mosaic::close_thread_datasets();
    rayon::broadcast(|_| mosaic::close_thread_datasets());
    result?;
    progress.finish();
    Ok(counts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn range_follows_gdal2tiles_meters_to_tile() {
        // The whole world at zoom 2 is tiles 0..=3 both ways.
        let h = std::f64::consts::PI * geo::EARTH_RADIUS_M;
        assert_eq!(tile_range([-h, -h, h, h], 2), (0, 0, 3, 3));
        // ceil(p / 256) - 1: a max edge exactly on a tile edge does not take the next tile,
        // a min edge exactly on one takes the tile before it (west, south), as gdal2tiles.
        let b = geo::tile_bounds(10, 300, 400);
        assert_eq!(tile_range(b, 10), (299, 400, 300, 401));
        let inner = [b[0] + 1.0, b[1] + 1.0, b[2] + 1.0, b[3] - 1.0];
        assert_eq!(tile_range(inner, 10), (300, 400, 301, 400));
    }

    #[test]
    fn overview_averages_with_alpha() {
        let mut nw = RgbaImage::new(TILE_PX, TILE_PX);
        for (x, y, p) in nw.enumerate_pixels_mut() {
            // Left column of each 2x2 block opaque red, right one transparent.
            *p = if x % 2 == 0 {
                Rgba([200, 0, 0, 255])
            } else {
                Rgba([0, 0, 0, 0])
            };
            let _ = y;
        }
        let o = overview([Some(nw), None, None, None]).unwrap();
        assert_eq!(o.get_pixel(0, 0).0, [200, 0, 0, 128]);
        assert_eq!(o.get_pixel(200, 10).0, [0, 0, 0, 0], "no NE child");
        assert!(overview([None, None, None, None]).is_none());
    }
}
